"""Crowd masks for a static camera: which pixels are crowd, which are floor.

Gridding every pixel (the paper's way) lets the still floor dilute the crowd's velocity; with a
mask only crowd pixels are particles of the P2G. The background is the temporal median of frames
sampled over the clip; a pixel is crowd where the (blurred) frame differs from it by more than a
threshold, cleaned with a morphological opening and closing.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

MASK_METHODS = ("median", "none")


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

    def __call__(self, gray: np.ndarray) -> np.ndarray:
        """[H, W] uint8 grey frame -> [H, W] uint8 mask (1 = crowd)."""
        diff = cv2.absdiff(cv2.GaussianBlur(gray, (3, 3), 0), self.background)
        m = (diff > self.threshold).astype(np.uint8)
        if self.kernel > 1:
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.kernel, self.kernel))
            m = cv2.morphologyEx(m, cv2.MORPH_OPEN, k)
            m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(
                cv2.MORPH_ELLIPSE, (3 * self.kernel, 3 * self.kernel)))
        return m
