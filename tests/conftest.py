"""Shared fixtures: the real data folder (skipped with a reason where absent), small videos."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
VTEST = SHARED_DATA / "video" / "vtest.avi"
JUELICH = SHARED_DATA / "juelich" / "040_c_56_h-.txt"


def need(path: Path) -> Path:
    """The path, or skip the test saying what is missing."""
    if not path.exists():
        pytest.skip(f"real data {path} is absent (../shared/data is not laid beside this clone)")
    return path


@pytest.fixture(autouse=True)
def no_user_config_dir(tmp_path_factory, monkeypatch):
    """Tests never read (or write) the user's own config folder: it points at a folder that does not exist."""
    monkeypatch.setenv("CROWDFLOW_CONFIG_DIR", str(tmp_path_factory.getbasetemp() / "no-user-config"))


@pytest.fixture
def one_torch_thread():
    """Run a test on one torch thread (fastest for small scenes on 2 shared cores), then restore."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def vtest() -> Path:
    return need(VTEST)


@pytest.fixture
def juelich() -> Path:
    return need(JUELICH)


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A smooth random texture [h, w] uint8 that optical flow can lock onto."""
    rng = np.random.default_rng(seed)
    img = rng.random((h // 4 + 2, w // 4 + 2)).astype(np.float32)
    img = cv2.resize(img, (w + 8, h + 8), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    img = (img - img.min()) / (img.max() - img.min())
    return (img * 220 + 20).astype(np.uint8)


def write_translation_video(path: Path, *, n: int = 12, h: int = 96, w: int = 128, shift=(0.6, -0.3),
                            fps: float = 25.0) -> tuple[float, float]:
    """A video of a texture translating by `shift` px/frame (sub-pixel, by warpAffine); lossless-ish MJPG."""
    base = textured(h + 40, w + 40)
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    for k in range(n):
        m = np.float32([[1, 0, -20 + shift[0] * k], [0, 1, -20 + shift[1] * k]])
        frame = cv2.warpAffine(base, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
        wr.write(cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    wr.release()
    return shift


@pytest.fixture
def translation_video(tmp_path: Path) -> tuple[Path, tuple[float, float]]:
    p = tmp_path / "shift.avi"
    return p, write_translation_video(p)
