"""An oblique camera made from a top-down render: every frame warped by a known homography.

The top-down render (crowdflow.synth.synthesize) has its true people field on a pixel grid at
`px_per_m`; warping its frames by a homography T (top-down px -> oblique px; the far side, the
top of the frame, shrunk as a tilted camera sees it) gives a video whose ground motion is known.
Its calibration is image_to_ground = S T^-1 with S = diag(1/px_per_m, 1/px_per_m, 1): the oblique
pixels to metres in the top-down frame (x right, y down, origin at its top-left corner).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from crowdflow.io.calibration import Calibration


def tilt_homography(width: int, height: int, *, far: float = 0.6, depth: float = 0.8) -> np.ndarray:
    """T [3, 3]: top-down px -> oblique px. The top edge keeps `far` of its width and the frame
    `depth` of its height (the bottom edge stays in place)."""
    src = np.float32([[0, 0], [width, 0], [width, height], [0, height]])
    inset = 0.5 * (1 - far) * width
    top = (1 - depth) * height
    dst = np.float32([[inset, top], [width - inset, top], [width, height], [0, height]])
    return cv2.getPerspectiveTransform(src, dst).astype(np.float64)


def oblique_calibration(tilt: np.ndarray, px_per_m: float) -> Calibration:
    """The oblique video's image-to-ground calibration (m in the top-down frame)."""
    s = np.diag([1.0 / px_per_m, 1.0 / px_per_m, 1.0])
    return Calibration(s @ np.linalg.inv(tilt), kind="matrix")


def warp_video(src: Path, dst: Path, tilt: np.ndarray) -> int:
    """Write the frames of src warped by `tilt` (same size, black outside) to dst; returns frames written."""
    cap = cv2.VideoCapture(str(src))
    fps = cap.get(cv2.CAP_PROP_FPS)
    w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    out = cv2.VideoWriter(str(dst), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    n = 0
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            out.write(cv2.warpPerspective(frame, tilt, (w, h), flags=cv2.INTER_LINEAR))
            n += 1
    finally:
        cap.release()
        out.release()
    return n
