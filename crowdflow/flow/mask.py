"""Crowd masks for a static camera: which pixels are crowd, which are floor.

Gridding every pixel (the paper's way) lets the still floor dilute the crowd's velocity; with a
mask only crowd pixels are particles of the P2G. Three masks:

- `median`: the background is the temporal median of frames sampled over the clip; a pixel is
  crowd where the (blurred) frame differs from it by more than a threshold, cleaned with a
  morphological opening and closing. It needs the floor to be seen in more than half the samples:
  where a crowd never leaves, the median is a blend of people and marks them as floor.
- `motion`: needs no floor. A pixel is crowd where its pair moves: flow speed above a few tenths
  of a pixel per frame, or the grey level changing between the pair's frames, closed over a
  person-sized kernel (a dense crowd shuffles; the floor does not move).
- `auto` (the default): the background is the mode of the sampled frames instead of their median:
  per pixel, the sampled value that most other samples agree with (within MODE_THRESHOLD grey
  levels, or three times the camera's noise where that is more, far tighter than the mask's threshold: dark heads of different people are alike within
  18 levels, the static floor is alike within 3), and the mean of those. The floor is static and looks the same in every sample that shows it, while the
  people covering a pixel differ from one another, so the floor wins as soon as it shows in more
  samples than any one look of a person, not only in more than half of them (where it does, the
  mode is the median's floor). Where even the mode is backed by fewer than MIN_SUPPORT of the
  samples, the floor shows in fewer than that share of the frames (were it seen more, its samples
  would back it): those pixels are crowd in every frame, wrong in under MIN_SUPPORT of them.
  (The motion mask there measured worse: a dense crowd shuffles too slowly for it.)

The background masks also mark the bodies themselves (`body_silhouette`, bit `BODY` of the coded mask
extract stores): the crowd mask is closed over a body's size so that the flow of a whole person is
gridded, which fills the floor between people too (in front of the rendered bottleneck's entrance its
crowd covered 0.81-0.89 of the area where the bodies covered 0.55-0.64). The silhouette is not closed,
so its share of a cell over a body's area counts the persons there (`crowdflow.analysis.density`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MASK_METHODS = ("auto", "median", "motion", "none")
MIN_SUPPORT = 0.2  # share of sampled frames that must agree with the mode for it to be the floor
MODE_THRESHOLD = 3.0  # grey levels: samples of the static floor agree this closely (blurred), people's looks do not
NOISE_FACTOR = 3.0  # and on a noisy camera within this many times its noise (rendered CCTV camera: 1.9 levels)
NOISE_PERCENTILE = 20.0  # of the pixels, ranked by their spread over the samples: where the noise is measured
MIN_UNRELIABLE_SHARE = 0.005  # of the frame: below it `auto` is the plain median mask
BODY = 2  # the coded mask's bit of a body pixel (`coded`; bit 0, value 1: crowd)
# at the floor's edge a body pixel differs from the floor by at least this share of the most in its 3 x 3
# neighbourhood (`body_silhouette`). Chosen on the rendered demo (clean and CCTV) and the Juelich corridor run with
# the 1.20 m exit (clean), not on the bottleneck the density is measured on: the mean over those three of the
# per-cell (0.4 m) body share's mean absolute error against the true masks', in crowded cells, 0.042 (0.052 at 0.5,
# 0.051 at 0.7, 0.045 testing every pixel at 0.6, 0.074 with no such test)
BODY_PEAK_SHARE = 0.6
_KERNEL_3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))


def _clean(m: np.ndarray, kernel: int) -> np.ndarray:
    """Morphological opening (drops specks) then closing (fills bodies) of a 0/1 mask."""
    if kernel > 1:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel, kernel))
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(
            cv2.MORPH_ELLIPSE, (3 * kernel, 3 * kernel)))
    return m


def body_silhouette(diff: np.ndarray, *, threshold: float, peak_share: float = BODY_PEAK_SHARE) -> np.ndarray:
    """[H, W] uint8, 1 where a pixel shows a person's body, from its difference to the floor (grey levels).

    A body pixel differs by more than `threshold` (the crowd mask's), and where its 3 x 3 neighbourhood touches
    the floor (a difference at most `threshold`), by at least `peak_share` of the largest difference in it: the
    blur of the camera and of the comparison spreads each body's contrast onto the floor around it, and the
    half-maximum of a blurred edge is where the edge was. Where two people touch, the fainter one's edge pixels
    stay (a body's edge against another is no halo). Opened (specks dropped), never closed: the floor between
    people stays floor.
    """
    peak = cv2.dilate(diff, _KERNEL_3)
    halo = (diff.astype(np.float32) < peak_share * peak) & (cv2.erode(diff, _KERNEL_3) <= threshold)
    body = ((diff > threshold) & ~halo).astype(np.uint8)
    return cv2.morphologyEx(body, cv2.MORPH_OPEN, _KERNEL_3)


@dataclass(frozen=True, kw_only=True)
class BackgroundMask:
    """Crowd mask by background difference.

    Attributes:
        background: [H, W] uint8, the temporal median of sampled frames.
        threshold: grey-level difference (0-255) above which a pixel is crowd.
        kernel: size (px) of the morphological clean-up.
    """

    background: np.ndarray
    threshold: float = 18.0
    kernel: int = 3

    @classmethod
    def from_frames(cls, frames: np.ndarray, *, threshold: float = 18.0, kernel: int = 3) -> BackgroundMask:
        """frames: [n, H, W] uint8 grey frames sampled over the clip."""
        bg = np.median(frames, axis=0).astype(np.uint8)
        return cls(background=cv2.GaussianBlur(bg, (3, 3), 0), threshold=threshold, kernel=kernel)

    def __call__(self, gray: np.ndarray, last: np.ndarray | None = None, flow: np.ndarray | None = None) -> np.ndarray:
        """[H, W] uint8 grey frame -> [H, W] uint8 mask (1 = crowd); the pair's other frame and flow are unused."""
        return self._crowd(self.difference(gray))

    def difference(self, gray: np.ndarray) -> np.ndarray:
        """[H, W] uint8 |blurred frame - background|."""
        return cv2.absdiff(cv2.GaussianBlur(gray, (3, 3), 0), self.background)

    def _crowd(self, diff: np.ndarray) -> np.ndarray:
        return _clean((diff > self.threshold).astype(np.uint8), self.kernel)

    def coded(self, gray: np.ndarray, last: np.ndarray | None = None, flow: np.ndarray | None = None) -> np.ndarray:
        """[H, W] uint8: 1 crowd, 1 + BODY crowd that shows a body (`body_silhouette`), 0 floor."""
        diff = self.difference(gray)
        crowd = self._crowd(diff)
        return crowd | (BODY * (body_silhouette(diff, threshold=self.threshold) & crowd)).astype(np.uint8)


@dataclass(frozen=True, kw_only=True)
class MotionMask:
    """Crowd mask from the motion of one pair, no floor needed.

    Attributes:
        speed: flow speed (px per frame) above which a pixel moves.
        threshold: grey-level change between the pair's frames above which a pixel moves.
        kernel: size (px) of the clean-up; the closing spans three times it (a body's size).
    """

    speed: float = 0.2
    threshold: float = 12.0
    kernel: int = 5

    def __call__(self, gray: np.ndarray, last: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """gray, last: [H, W] uint8 frames of the pair; flow: [H, W, 2] px per frame -> [H, W] uint8 (1 = crowd)."""
        moving = np.hypot(flow[..., 0], flow[..., 1]) > self.speed
        change = cv2.absdiff(cv2.GaussianBlur(gray, (5, 5), 0), cv2.GaussianBlur(last, (5, 5), 0)) > self.threshold
        return _clean((moving | change).astype(np.uint8), self.kernel)


def mode_background(frames: np.ndarray, *, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """The per-pixel mode of sampled frames: ([H, W] uint8 background, [H, W] share of samples backing it).

    Each blurred sample's support is the number of samples within `threshold` of it (n^2 frame
    differences, no loop over pixels); the background is the mean of the samples that agree with
    the best-supported one.
    """
    b = np.stack([cv2.GaussianBlur(f, (3, 3), 0) for f in frames]).astype(np.int16)  # [n, H, W]
    support = np.stack([(np.abs(b - bi) <= threshold).sum(axis=0, dtype=np.int16) for bi in b])  # [n, H, W]
    best = np.argmax(support, axis=0)
    mode = np.take_along_axis(b, best[None], axis=0)[0]
    agree = np.abs(b - mode) <= threshold
    bg = (np.where(agree, b, 0).sum(axis=0) / np.maximum(agree.sum(axis=0), 1)).round().astype(np.uint8)
    return bg, np.take_along_axis(support, best[None], axis=0)[0] / len(frames)


def sample_noise(frames: np.ndarray) -> float:
    """The camera's noise (grey levels, one sigma, blurred as the mode compares them) in sampled
    frames: 1.4826 x each pixel's median absolute deviation over the samples, at the NOISE_PERCENTILE
    of the pixels (those that show the floor in nearly every sample, whose deviation is the noise
    alone, even where a crowd covers most of the frame most of the time); 0 for a clean camera."""
    b = np.stack([cv2.GaussianBlur(f.astype(np.float32), (3, 3), 0) for f in frames])
    mad = np.median(np.abs(b - np.median(b, axis=0)), axis=0)
    return float(1.4826 * np.percentile(mad, NOISE_PERCENTILE))


def mode_threshold(frames: np.ndarray) -> float:
    """How closely samples of the floor agree: MODE_THRESHOLD, or NOISE_FACTOR x the noise where more.
    With the fixed 3 levels the floor of a noisy camera agreed with too few of its own samples: 23 %
    of the area in front of the rendered bottleneck's entrance was crowd throughout, the empty floor too."""
    return max(MODE_THRESHOLD, NOISE_FACTOR * sample_noise(frames))


@dataclass(frozen=True, kw_only=True)
class AutoMask:
    """Background difference against the mode where the floor was seen, crowd where it hardly ever was.

    Attributes:
        background: the mode background's mask.
        unreliable: [H, W] bool, pixels whose mode fewer than MIN_SUPPORT of the samples agree with.
    """

    background: BackgroundMask
    unreliable: np.ndarray

    @classmethod
    def from_frames(cls, frames: np.ndarray, *, threshold: float = 18.0) -> AutoMask:
        """frames: [n, H, W] uint8 grey frames sampled over the clip."""
        bg, support = mode_background(frames, threshold=mode_threshold(frames))
        return cls(background=BackgroundMask(background=bg, threshold=threshold), unreliable=support < MIN_SUPPORT)

    @property
    def covered_share(self) -> float:
        """Share of the frame's pixels whose floor hardly ever shows (crowd in every frame)."""
        return float(self.unreliable.mean())

    def __call__(self, gray: np.ndarray, last: np.ndarray | None = None, flow: np.ndarray | None = None) -> np.ndarray:
        """[H, W] uint8 grey frame -> [H, W] uint8 mask (1 = crowd)."""
        m = self.background(gray)
        m[self.unreliable] = 1
        return m

    def coded(self, gray: np.ndarray, last: np.ndarray | None = None, flow: np.ndarray | None = None) -> np.ndarray:
        """`BackgroundMask.coded`; where the floor hardly ever shows, crowd and body throughout."""
        m = self.background.coded(gray)
        m[self.unreliable] = 1 | BODY
        return m


SAMPLED_MASKS = ("median", "auto")  # masks estimated from frames sampled over the window (kept for a resume)


def choose_mask(method: str, frames: np.ndarray | None, *, threshold: float = 18.0):
    """(mask function or None, what was used) for a mask method and the frames sampled over the clip.

    `auto` is the plain mode background where the floor shows everywhere (pixels without it under
    MIN_UNRELIABLE_SHARE of the frame); `median` and `auto` need two sampled frames at least.
    """
    if method == "none":
        return None, "none"
    if method == "motion":
        return MotionMask(), "motion"
    if frames is None or len(frames) < 2:
        return None, "none (too few frames for a background)"
    if method == "median":
        return BackgroundMask.from_frames(frames, threshold=threshold), "median"
    auto = AutoMask.from_frames(frames, threshold=threshold)
    if auto.covered_share < MIN_UNRELIABLE_SHARE:
        return auto.background, "auto: mode background (the floor shows everywhere)"
    return auto, (f"auto: mode background; {100 * auto.covered_share:.1f} % of the pixels crowd throughout "
                  f"(floor in under {100 * MIN_SUPPORT:.0f} % of the samples)")


def coded_mask(mask):
    """The function extract stores a mask with: a background mask's `coded` (crowd and bodies), else the mask."""
    return getattr(mask, "coded", mask)


def codes_bodies(mask) -> bool:
    """Whether `coded_mask(mask)` marks the bodies too."""
    return hasattr(mask, "coded")


def crowd_of(coded: np.ndarray) -> np.ndarray:
    """The crowd bit of a stored mask (0 / 1, its dtype)."""
    return np.bitwise_and(coded, 1)


def body_of(coded: np.ndarray) -> np.ndarray:
    """The body bit of a stored mask (0 / 1, its dtype)."""
    return np.right_shift(np.bitwise_and(coded, BODY), 1)


def mask_state(mask) -> dict[str, np.ndarray] | None:
    """The arrays a sampled mask is rebuilt from (`mask_from_state`): its background, and where the
    floor hardly ever shows for `AutoMask`; None for a mask with no state (motion, none)."""
    if isinstance(mask, AutoMask):
        return {"background": mask.background.background, "kernel": np.asarray(mask.background.kernel),
                "unreliable": mask.unreliable}
    if isinstance(mask, BackgroundMask):
        return {"background": mask.background, "kernel": np.asarray(mask.kernel)}
    return None


def mask_from_state(state: dict[str, np.ndarray], *, threshold: float):
    """The mask `mask_state` was taken from (the same threshold gives the same masks)."""
    bg = BackgroundMask(background=np.asarray(state["background"], dtype=np.uint8), threshold=threshold,
                        kernel=int(state["kernel"]))
    if "unreliable" in state:
        return AutoMask(background=bg, unreliable=np.asarray(state["unreliable"], dtype=bool))
    return bg
