"""Crowd masks where the floor is seldom or never seen: the mode background and the covered fallback.

A static textured floor; three bands of columns that people cover in a share of the frames:
- 40 %: the floor shows in most frames, the median and the mode both find it;
- 60 %: the median is a person's grey (people's greys alike within 18 levels), the mode is the floor;
- 90 %: the floor shows in under MIN_SUPPORT of the samples: `auto` marks the band crowd throughout.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from crowdflow.flow.mask import MIN_SUPPORT, AutoMask, BackgroundMask, choose_mask

H, W, N_FRAMES = 24, 60, 31
BANDS = {(0, 20): 0.4, (20, 40): 0.6, (40, 60): 0.9}


def _scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(frames [n, H, W] uint8, true mask [n, H, W] bool): people as dark blocks of varied grey."""
    rng = np.random.default_rng(seed)
    floor = (120 + 15 * np.sin(np.arange(W) / 3.0)[None, :] + 10 * np.cos(np.arange(H) / 4.0)[:, None])
    frames = np.repeat(floor[None], N_FRAMES, 0)
    truth = np.zeros(frames.shape, bool)
    for (c0, c1), share in BANDS.items():
        covered = rng.permutation(N_FRAMES) < round(share * N_FRAMES)
        looks = rng.permutation(np.linspace(25, 85, covered.sum()))  # every person a different grey
        for t, grey in zip(np.flatnonzero(covered), looks):
            frames[t, :, c0:c1] = grey
            truth[t, :, c0:c1] = True
    return np.clip(frames, 0, 255).astype(np.uint8), truth


def _errors(mask_fn, frames: np.ndarray, truth: np.ndarray) -> dict[tuple[int, int], float]:
    m = np.stack([mask_fn(f) for f in frames]).astype(bool)
    return {band: float((m[..., band[0]:band[1]] != truth[..., band[0]:band[1]]).mean()) for band in BANDS}


def test_the_mode_finds_a_floor_the_median_misses_and_covered_pixels_are_crowd():
    frames, truth = _scene()
    median = _errors(BackgroundMask.from_frames(frames), frames, truth)
    auto_fn, used = choose_mask("auto", frames)
    assert isinstance(auto_fn, AutoMask) and "crowd throughout" in used
    auto = _errors(auto_fn, frames, truth)
    assert median[(0, 20)] < 0.05 and auto[(0, 20)] < 0.05, (median, auto)
    assert median[(20, 40)] > 0.5 and auto[(20, 40)] < 0.05, (median, auto)
    assert median[(40, 60)] > 0.5 and auto[(40, 60)] < 0.15, (median, auto)  # the floor in 3 of 31 frames
    assert auto_fn.unreliable[:, 42:].all() and not auto_fn.unreliable[:, :38].any()  # (band edges blurred)
    assert MIN_SUPPORT > 0.1


def test_auto_is_the_plain_mode_background_where_the_floor_shows():
    frames, _ = _scene()
    fn, used = choose_mask("auto", frames[:, :, :20])
    assert isinstance(fn, BackgroundMask) and "floor shows everywhere" in used
    assert choose_mask("none", frames)[0] is None
    assert choose_mask("median", frames[:1])[1].startswith("none")


@pytest.mark.parametrize("mask", ["auto", "motion"])
def test_extract_records_the_mask_used(tmp_path: Path, mask: str):
    import cv2

    from crowdflow.flow.extract import ExtractParams, compute_flow
    from crowdflow.io import names as N

    frames, _ = _scene()
    vw = cv2.VideoWriter(str(tmp_path / "v.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (W * 4, H * 4))
    for f in frames:
        vw.write(cv2.cvtColor(cv2.resize(f, (W * 4, H * 4), interpolation=cv2.INTER_NEAREST), cv2.COLOR_GRAY2BGR))
    vw.release()
    info = compute_flow(tmp_path / "v.avi", tmp_path / "f.h5", ExtractParams(mask=mask, stride=1), show_progress=False)
    with h5py.File(tmp_path / "f.h5") as f:
        assert f.attrs[N.H5_ATTR_MASK_METHOD] == info["mask"] and info["mask"].startswith(mask)
        assert f[N.H5_MASK].shape[0] == info["pairs"]


def test_background_samples_spread_over_the_window_after_a_late_start(tmp_path):
    """A window that starts half-way still gets its n samples (spaced over the frames left, not the whole video)."""
    from crowdflow.flow.video import probe, sample_frames
    from tests.conftest import write_translation_video

    path = tmp_path / "v.avi"
    write_translation_video(path, n=60, h=32, w=48, fps=10.0)
    info = probe(path)
    assert len(sample_frames(info, n=10)) == 10
    assert len(sample_frames(info, n=10, start=3.0)) == 10
