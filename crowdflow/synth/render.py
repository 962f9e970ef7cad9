"""Render trajectories as a top-down video whose true motion is known.

Each person is a textured head-and-shoulders blob of a body's size (shoulders an ellipse, the
head a disc) that keeps its heading, so it moves rigidly (a pure translation) with the person:
every pixel it covers moves exactly by the person's displacement between two frames. The floor
is a static texture; walls and obstacles (outside the walkable area) are drawn darker.

Vectorised per frame: the pixels of every person's sprite window are evaluated at once
([people, S, S] arrays), and each pixel's front person (and the one behind it) are found by one
sort of (pixel, depth) keys. There is no loop over pixels or people.

Coordinates: image pixels, x right, y down; pixel (r, c) has its centre at (c + 0.5, r + 0.5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from crowdflow.io.trajectories import Trajectories

CAMERAS = ("clean", "cctv")


@dataclass(frozen=True, kw_only=True)
class Body:
    """A person seen from above, metres.

    Attributes:
        shoulder_half_width: half the shoulder width (lateral semi-axis of the ellipse).
        shoulder_half_depth: half the chest depth (forward semi-axis).
        head_radius: radius of the head disc.
        head_forward: how far the head sits in front of the shoulders' centre.
        size_spread: people's sizes vary uniformly by +- this fraction.
    """

    shoulder_half_width: float = 0.22
    shoulder_half_depth: float = 0.13
    head_radius: float = 0.095
    head_forward: float = 0.02
    size_spread: float = 0.1

    @property
    def extent(self) -> float:
        """Largest distance of a body point from the person's position (m), at the largest size."""
        r = max(self.shoulder_half_width, self.head_forward + self.head_radius)
        return r * (1 + self.size_spread)


@dataclass(frozen=True)
class People:
    """Per-person appearance, fixed over the video (index k = rank of the id among all ids).

    Attributes:
        ids: [P] sorted person ids.
        heading: [P, 2] unit forward vector in image coordinates.
        scale: [P] body size factor.
        depth: [P] drawing order (higher is in front), a permutation of 0..P-1.
        cloth: [P, 3] BGR in [0, 1]; hair: [P, 3].
        wave: [P, 3, 2] texture wave vectors (rad per metre, body frame); phase: [P, 3].
    """

    ids: np.ndarray
    heading: np.ndarray
    scale: np.ndarray
    depth: np.ndarray
    cloth: np.ndarray
    hair: np.ndarray
    wave: np.ndarray
    phase: np.ndarray

    def index(self, ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.ids, ids)


def make_people(traj: Trajectories, body: Body, *, px_per_m: float, seed: int = 0) -> People:
    """Appearance of every person: heading along their overall displacement, random looks."""
    ids, first = np.unique(traj.id, return_index=True)
    last = np.r_[first[1:], traj.id.size] - 1
    rng = np.random.default_rng(seed)
    p = ids.size
    d = np.stack((traj.x[last] - traj.x[first], traj.y[last] - traj.y[first]), axis=-1)
    angle = rng.uniform(0, 2 * np.pi, p)
    rand = np.stack((np.cos(angle), np.sin(angle)), axis=-1)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    moving = norm[:, 0] > 0.3 * px_per_m  # moved more than 0.3 m (trajectories are in px)
    heading = np.where(moving[:, None], d / np.maximum(norm, 1e-9), rand)
    hue = rng.uniform(0, 180, p)
    sat = rng.uniform(40, 200, p)
    val = rng.uniform(50, 235, p)
    hsv = np.stack((hue, sat, val), axis=-1).astype(np.uint8)[None]
    cloth = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)[0].astype(np.float64) / 255.0
    hair = (rng.uniform(0.05, 0.45, (p, 1)) * np.array([[0.8, 0.9, 1.0]]))
    wavelength = np.maximum(rng.uniform(0.05, 0.14, (p, 3)), 4.0 / px_per_m)  # m, >= 4 px
    theta = rng.uniform(0, np.pi, (p, 3))
    wave = (2 * np.pi / wavelength)[..., None] * np.stack((np.cos(theta), np.sin(theta)), axis=-1)
    return People(ids=ids, heading=heading, scale=1 + body.size_spread * rng.uniform(-1, 1, p),
                  depth=rng.permutation(p), cloth=cloth, hair=hair, wave=wave,
                  phase=rng.uniform(0, 2 * np.pi, (p, 3)))


@dataclass(frozen=True)
class Sprites:
    """Every person's sprite window in one frame, flattened to the pixels they may cover.

    Attributes:
        person: [M] row into the frame's people; pix: [M] flat pixel index r * W + c.
        alpha: [M] coverage in [0, 1]; color: [M, 3] BGR in [0, 1].
    """

    person: np.ndarray
    pix: np.ndarray
    alpha: np.ndarray
    color: np.ndarray | None


def sprites(x: np.ndarray, y: np.ndarray, k: np.ndarray, people: People, body: Body, *, px_per_m: float,
            height: int, width: int, with_color: bool = True) -> Sprites:
    """Evaluate the bodies of the people at (x, y) px (appearance rows k) on their sprite windows."""
    s = int(math.ceil(2 * body.extent * px_per_m)) + 3
    c0 = np.floor(x - s / 2).astype(np.int64)
    r0 = np.floor(y - s / 2).astype(np.int64)
    off = np.arange(s)
    cols = c0[:, None, None] + off[None, None, :]  # [n, 1, s]
    rows = r0[:, None, None] + off[None, :, None]  # [n, s, 1]
    f32 = np.float32  # offsets within a sprite: float32 is exact to ~1e-6 px
    dx = ((c0 - x + 0.5).astype(f32)[:, None, None] + off.astype(f32)[None, None, :]) / f32(px_per_m)  # m
    dy = ((r0 - y + 0.5).astype(f32)[:, None, None] + off.astype(f32)[None, :, None]) / f32(px_per_m)
    h = people.heading[k].astype(f32)
    sc = people.scale[k].astype(f32)[:, None, None]
    fwd = (dx * h[:, 0, None, None] + dy * h[:, 1, None, None]) / sc  # body frame, m
    lat = (-dx * h[:, 1, None, None] + dy * h[:, 0, None, None]) / sc
    q = np.sqrt((fwd / body.shoulder_half_depth) ** 2 + (lat / body.shoulder_half_width) ** 2)
    edge_px = body.shoulder_half_depth * px_per_m * sc  # ~px per unit of q along the short axis
    a_sh = np.clip(0.5 + (1.0 - q) * edge_px, 0.0, 1.0)
    rh = np.hypot(fwd - body.head_forward, lat)
    a_hd = np.clip(0.5 + (body.head_radius - rh) * px_per_m * sc, 0.0, 1.0)
    alpha = np.maximum(a_sh, a_hd)
    inside = (alpha > 0) & (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    n = x.size
    person = np.broadcast_to(np.arange(n)[:, None, None], inside.shape)[inside]
    pix = (np.broadcast_to(rows, inside.shape) * width + np.broadcast_to(cols, inside.shape))[inside]
    color = None
    if with_color:
        kp = k[person]
        color = _body_color(fwd[inside], lat[inside], q[inside], rh[inside], a_hd[inside], people, kp, body)
    return Sprites(person=person, pix=pix, alpha=alpha[inside], color=color)


def _body_color(fwd, lat, q, rh, a_hd, people: People, kp, body: Body) -> np.ndarray:
    """[M, 3] BGR of body points (body frame fwd, lat in m) of people kp: textured cloth shaded
    towards the shoulders' rim, the head's hair over it. The texture is fixed to the body."""
    f32 = np.float32
    w = people.wave[kp].astype(f32)  # [M, 3, 2]
    arg = fwd.astype(f32)[:, None] * w[..., 0] + lat.astype(f32)[:, None] * w[..., 1] + people.phase[kp].astype(f32)
    tex = np.sin(arg).mean(axis=-1)  # [-1, 1]
    cloth_shade = (0.78 + 0.22 * tex) * (1.0 - 0.35 * np.minimum(q, 1).astype(f32) ** 2)
    hair_shade = (0.85 + 0.3 * tex) * (1.0 - 0.4 * np.minimum(rh / body.head_radius, 1).astype(f32) ** 2)
    a = a_hd.astype(f32)[:, None]
    return (a * people.hair[kp].astype(f32) * hair_shade[:, None]
            + (1 - a) * people.cloth[kp].astype(f32) * cloth_shade[:, None])


def front_two(pix: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For candidate (pixel, depth) pairs: the frontmost and second candidate of each covered pixel.

    Returns:
        covered: [K] flat pixel indices; top: [K] candidate index of the front one; second: [K]
        candidate index of the one behind it, or -1.
    """
    n_depth = int(depth.max()) + 1 if depth.size else 1
    order = np.argsort(pix * n_depth + depth, kind="stable")
    sp = pix[order]
    last = np.r_[sp[1:] != sp[:-1], True]
    top_pos = np.flatnonzero(last)
    prev = np.maximum(top_pos - 1, 0)
    has_second = (top_pos > 0) & (sp[prev] == sp[top_pos])
    second = np.where(has_second, order[prev], -1)
    return sp[top_pos], order[top_pos], second


@dataclass(frozen=True)
class Ownership:
    """Which person each pixel shows (alpha >= 0.5): the truth mask and per-pixel flow source.

    Attributes:
        owner: [H, W] int, row into the frame's people, -1 on the floor.
    """

    owner: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.owner >= 0


def owner_map(sp: Sprites, depth: np.ndarray, *, height: int, width: int) -> Ownership:
    """The front person of each pixel that a body covers at least half (depth: [n] drawing order)."""
    owner = np.full(height * width, -1, dtype=np.int64)
    keep = sp.alpha >= 0.5
    if keep.any():
        person = sp.person[keep]
        covered, top, _ = front_two(sp.pix[keep], depth[person])
        owner[covered] = person[top]
    return Ownership(owner=owner.reshape(height, width))


def composite(floor: np.ndarray, sp: Sprites, depth: np.ndarray) -> np.ndarray:
    """The frame: the front body over the one behind it over the floor, by their coverage.

    Args:
        floor: [H, W, 3] float BGR in [0, 1]; depth: [n] drawing order of the frame's people.
    """
    h, w, _ = floor.shape
    out = floor.reshape(-1, 3).copy()
    if sp.pix.size == 0:
        return out.reshape(h, w, 3)
    covered, top, second = front_two(sp.pix, depth[sp.person])
    under = out[covered]
    has2 = second >= 0
    s2 = second[has2]
    under[has2] = sp.alpha[s2, None] * sp.color[s2] + (1 - sp.alpha[s2, None]) * under[has2]
    a1 = sp.alpha[top, None]
    out[covered] = a1 * sp.color[top] + (1 - a1) * under
    return out.reshape(h, w, 3)


# --- the static scene ---------------------------------------------------------------------


def _noise(rng: np.random.Generator, h: int, w: int, sigmas: tuple[float, ...]) -> np.ndarray:
    out = np.zeros((h, w), np.float32)
    for s in sigmas:
        n = cv2.GaussianBlur(rng.standard_normal((h, w)).astype(np.float32), (0, 0), s)
        out += n / (n.std() + 1e-9) / len(sigmas)
    return out


def floor_image(walkable_mask: np.ndarray, *, px_per_m: float, exit_mask: np.ndarray | None = None,
                seed: int = 0) -> np.ndarray:
    """[H, W, 3] BGR in [0, 1]: textured concrete where walkable, dark textured walls elsewhere."""
    h, w = walkable_mask.shape
    rng = np.random.default_rng(seed + 1)
    fine = max(0.8, 0.02 * px_per_m)
    tex = _noise(rng, h, w, (fine, 2.5 * fine, 8 * fine))
    yy, xx = np.mgrid[0:h, 0:w]
    tile = max(4, int(round(0.5 * px_per_m)))
    grout = ((xx % tile) < max(1, tile // 20)) | ((yy % tile) < max(1, tile // 20))
    floor = 0.55 + 0.08 * tex - 0.08 * grout
    wall = 0.22 + 0.05 * _noise(rng, h, w, (fine, 4 * fine))
    grey = np.where(walkable_mask, floor, wall)
    img = np.repeat(grey[..., None], 3, axis=-1) * np.array([0.95, 1.0, 1.05], np.float32)
    if exit_mask is not None:
        img[exit_mask] = img[exit_mask] * np.array([0.75, 1.05, 0.75], np.float32)
    return np.clip(img, 0, 1)


def apply_camera(frame: np.ndarray, camera: str, rng: np.random.Generator) -> np.ndarray:
    """[H, W, 3] float [0, 1] -> uint8 BGR as the camera records it.

    `clean`: quantised only. `cctv`: optical blur (sigma 1 px), sensor noise (shot and read noise,
    ~3 % of full scale) and JPEG compression at quality 35, before the video's own encoding.
    """
    if camera == "clean":
        return np.clip(frame * 255 + 0.5, 0, 255).astype(np.uint8)
    img = cv2.GaussianBlur(frame.astype(np.float32), (0, 0), 1.0)
    noise = rng.standard_normal(img.shape).astype(np.float32) * np.sqrt(0.02**2 + 0.0008 * img)
    img = np.clip((img + noise) * 255 + 0.5, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 35])
    return cv2.imdecode(buf, cv2.IMREAD_COLOR)
