"""Optical flow backends behind a registry: OpenCV DIS and Farneback.

A backend is built from its parameters once and then called on pairs of grey frames; it returns
the flow [H, W, 2] (u, v) in px from the first frame to the second, float32. A built backend may be
called from several threads at once (extract computes pairs on a pool).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from crowdflow.errors import BadInput

DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}

FlowFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True, kw_only=True)
class FlowMethod:
    """A flow method and its parameters (all of which change the result).

    Attributes:
        method: `dis` or `farneback`.
        preset: DIS preset (ultrafast, fast, medium).
        finest_scale: DIS finest pyramid level (0 = full resolution); None keeps the preset's.
    """

    method: str = "dis"
    preset: str = "medium"
    finest_scale: int | None = None

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise BadInput(f"unknown flow method '{self.method}'", f"choose one of {', '.join(METHODS)}")
        if self.preset not in DIS_PRESETS:
            raise BadInput(f"unknown DIS preset '{self.preset}'", f"choose one of {', '.join(DIS_PRESETS)}")
        if self.finest_scale is not None and not 0 <= self.finest_scale <= 6:
            raise BadInput(f"--finest-scale {self.finest_scale} is out of range", "use 0 (full resolution) to 6")

    def params(self) -> dict:
        if self.method == "dis":
            return {"preset": self.preset, "finest_scale": self.finest_scale}
        return {"pyr_scale": 0.5, "levels": 3, "winsize": 15, "iterations": 3, "poly_n": 5, "poly_sigma": 1.2}

    def build(self) -> FlowFn:
        return METHODS[self.method](self)


def _dis(m: FlowMethod) -> FlowFn:
    local = threading.local()  # a DIS object holds its buffers: one per thread that calls

    def calc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        dis = getattr(local, "dis", None)
        if dis is None:
            dis = local.dis = cv2.DISOpticalFlow_create(DIS_PRESETS[m.preset])
            if m.finest_scale is not None:
                dis.setFinestScale(int(m.finest_scale))
        try:
            return dis.calc(a, b, None)
        except cv2.error as exc:  # its size assertions ("width or height >= 12"), as one line
            from crowdflow.errors import BadInput

            raise BadInput(f"DIS flow failed on {a.shape[1]} x {a.shape[0]} px frames (OpenCV: "
                           f"{str(exc).strip().splitlines()[-1][:120]})", "pass --method farneback") from None

    return calc


def _farneback(m: FlowMethod) -> FlowFn:
    p = m.params()

    def calc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return cv2.calcOpticalFlowFarneback(a, b, None, p["pyr_scale"], p["levels"], p["winsize"],
                                            p["iterations"], p["poly_n"], p["poly_sigma"], 0)

    return calc


METHODS: dict[str, Callable[[FlowMethod], FlowFn]] = {"dis": _dis, "farneback": _farneback}
