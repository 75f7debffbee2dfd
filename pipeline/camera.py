"""Camera intrinsics: the calibration YAML that the pipeline reads (and the phantom writes).

Format (pixels of the given ``width`` x ``height``)::

    model: PINHOLE | OPENCV | OPENCV_FISHEYE
    width: 320
    height: 256
    fx: 250.0
    fy: 250.0
    cx: 160.0
    cy: 128.0
    dist: []            # OPENCV: [k1, k2, p1, p2(, k3)]; OPENCV_FISHEYE: [k1, k2, k3, k4]

Camera frame convention everywhere: OpenCV (x right, y down, z forward, metres or mm as named).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from pipeline.errors import InputError, yaml_problem
from pipeline.io_utils import write_text

MODELS = {"PINHOLE": 0, "OPENCV": (4, 5, 8), "OPENCV_FISHEYE": (4,)}


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics plus an optional OpenCV distortion model, in pixels."""

    model: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, ...] = field(default_factory=tuple)

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return self.model != "PINHOLE" and any(abs(d) > 0 for d in self.dist)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The same camera for frames resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=int(width),
            height=int(height),
            fx=self.fx * sx,
            fy=self.fy * sy,
            # pixel-centre convention: continuous coordinate of pixel i centre is i + 0.5
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "dist": list(self.dist),
        }

    def colmap_params(self) -> tuple[str, list[float]]:
        """(COLMAP model name, params) for this camera (after undistortion use PINHOLE)."""
        if self.model == "PINHOLE":
            return "PINHOLE", [self.fx, self.fy, self.cx, self.cy]
        if self.model == "OPENCV_FISHEYE":
            return "OPENCV_FISHEYE", [self.fx, self.fy, self.cx, self.cy, *self.dist[:4]]
        d = list(self.dist) + [0.0] * (4 - len(self.dist))
        return "OPENCV", [self.fx, self.fy, self.cx, self.cy, *d[:4]]


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read a calibration YAML (see module docstring); :class:`InputError` when malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"intrinsics file {path} not found; pass --intrinsics calib.yaml")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise InputError(f"intrinsics file {path} is not valid YAML: {yaml_problem(exc)}") from exc
    if not isinstance(data, dict):
        raise InputError(f"intrinsics file {path} must be a mapping with keys model, width, height, fx, fy, cx, cy, dist")
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in data]
    if missing:
        raise InputError(f"intrinsics file {path} lacks {', '.join(missing)}; expected model, width, height, fx, fy, cx, cy, dist")
    model = str(data.get("model", "PINHOLE")).upper()
    if model not in MODELS:
        raise InputError(f"intrinsics file {path}: model {model!r} unknown; use one of {', '.join(MODELS)}")
    try:
        vals = {k: float(data[k]) for k in ("fx", "fy", "cx", "cy")}
        width, height = int(data["width"]), int(data["height"])
        dist = tuple(float(d) for d in (data.get("dist") or []))
    except (TypeError, ValueError) as exc:
        raise InputError(f"intrinsics file {path}: values must be numbers ({exc})") from exc
    if width <= 0 or height <= 0 or vals["fx"] <= 0 or vals["fy"] <= 0:
        raise InputError(f"intrinsics file {path}: width, height, fx and fy must be positive")
    if not all(math.isfinite(v) for v in (*vals.values(), *dist)):
        raise InputError(f"intrinsics file {path}: values must be finite")
    allowed = MODELS[model]
    if model == "PINHOLE" and any(dist):
        raise InputError(f"intrinsics file {path}: PINHOLE takes no distortion; use model OPENCV")
    if model != "PINHOLE" and len(dist) not in allowed:
        raise InputError(f"intrinsics file {path}: {model} needs {' or '.join(map(str, allowed))} distortion values, got {len(dist)}")
    return Intrinsics(model=model, width=width, height=height, dist=dist, **vals)


def save_intrinsics(path: str | Path, intr: Intrinsics) -> Path:
    """Write ``intr`` as calibration YAML atomically."""
    return write_text(path, yaml.safe_dump(intr.to_dict(), sort_keys=False))
