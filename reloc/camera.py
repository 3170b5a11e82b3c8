"""Camera models: pinhole intrinsics plus OpenCV radial-tangential distortion.

Conventions
-----------
* Pixel coordinates follow OpenCV: (0, 0) is the centre of the top-left pixel,
  x grows to the right, y downwards.
* The camera frame is OpenCV's: x right, y down, z forward (optical axis).
* ``dist`` holds OpenCV's 5-parameter model in OpenCV order (k1, k2, p1, p2, k3).
* TUM depth images are registered to the *raw* (distorted) colour image, so
  depth is looked up at the raw keypoint pixel while every geometric step uses
  the undistorted coordinates (``Camera.undistort_points``).

Presets ``fr1``, ``fr2`` and ``fr3`` carry the intrinsics TUM publishes for its
three Kinects (fr3 images are already undistorted, so its distortion is zero).
``resolve_camera`` picks one from a ``rgbd_dataset_freiburgN_*`` folder name, a
``camera.yaml`` inside the sequence folder, or an explicit ``--camera`` value.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from reloc.errors import CameraError, FormatError

logger = logging.getLogger(__name__)

DEFAULT_DEPTH_SCALE = 5000.0  # TUM: depth PNG value per metre


@dataclass(frozen=True)
class Camera:
    """A pinhole camera with OpenCV distortion.

    Attributes are in pixels except ``dist`` (unitless) and ``depth_scale``
    (depth-image units per metre; TUM uses 5000).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    width: int = 640
    height: int = 480
    depth_scale: float = DEFAULT_DEPTH_SCALE
    name: str = "custom"

    def __post_init__(self) -> None:
        values = [self.fx, self.fy, self.cx, self.cy, *self.dist, self.depth_scale]
        if not all(math.isfinite(float(v)) for v in values):
            raise CameraError(f"camera '{self.name}' has a non-finite parameter")
        if self.fx <= 0 or self.fy <= 0:
            raise CameraError(f"camera '{self.name}': focal lengths must be > 0")
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"camera '{self.name}': width and height must be > 0")
        if self.depth_scale <= 0:
            raise CameraError(f"camera '{self.name}': depth scale must be > 0")
        if len(self.dist) != 5:
            raise CameraError(f"camera '{self.name}': distortion needs 5 values (k1 k2 p1 p2 k3)")

    @property
    def K(self) -> np.ndarray:
        """3x3 float64 intrinsic matrix."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(5,) float64 distortion coefficients k1 k2 p1 p2 k3."""
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return any(abs(d) > 0.0 for d in self.dist)

    def undistort_points(self, points_px: np.ndarray) -> np.ndarray:
        """Raw (distorted) pixel coordinates (N, 2) -> undistorted pixel coordinates (N, 2).

        The result is in the ideal pinhole image with the same K.
        """
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        if not self.is_distorted or len(pts) == 0:
            return pts.copy()
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
        out = cv2.undistortPoints(
            pts.reshape(-1, 1, 2), self.K, self.dist_coeffs, R=None, P=self.K, criteria=criteria
        )
        return out.reshape(-1, 2)

    def distort_points(self, points_px: np.ndarray) -> np.ndarray:
        """Undistorted pixel coordinates (N, 2) -> raw pixel coordinates (N, 2)."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        if not self.is_distorted or len(pts) == 0:
            return pts.copy()
        normalized = (pts - [self.cx, self.cy]) / [self.fx, self.fy]
        obj = np.hstack([normalized, np.ones((len(pts), 1))])
        out, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), self.K, self.dist_coeffs)
        return out.reshape(-1, 2)

    def backproject(self, points_px: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Undistorted pixels (N, 2) and depths z (N,) in metres -> camera-frame points (N, 3)."""
        pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        x = (pts[:, 0] - self.cx) / self.fx * z
        y = (pts[:, 1] - self.cy) / self.fy * z
        return np.stack([x, y, z], axis=1)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> undistorted pixel coordinates (N, 2)."""
        p = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        return np.stack([p[:, 0] / z * self.fx + self.cx, p[:, 1] / z * self.fy + self.cy], axis=1)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["dist"] = list(self.dist)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        try:
            return cls(
                fx=float(d["fx"]),
                fy=float(d["fy"]),
                cx=float(d["cx"]),
                cy=float(d["cy"]),
                dist=tuple(float(v) for v in d["dist"]),  # type: ignore[arg-type]
                width=int(d["width"]),
                height=int(d["height"]),
                depth_scale=float(d["depth_scale"]),
                name=str(d.get("name", "custom")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CameraError(f"incomplete camera description: {exc}") from exc


PRESETS: dict[str, Camera] = {
    # TUM RGB-D "Freiburg 1" Kinect (ROS default calibration published by TUM).
    "fr1": Camera(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
                  640, 480, DEFAULT_DEPTH_SCALE, "fr1"),
    "fr2": Camera(520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
                  640, 480, DEFAULT_DEPTH_SCALE, "fr2"),
    # fr3 images are published undistorted.
    "fr3": Camera(535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0),
                  640, 480, DEFAULT_DEPTH_SCALE, "fr3"),
}

_YAML_KEYS = {
    "Camera.fx": "fx", "Camera.fy": "fy", "Camera.cx": "cx", "Camera.cy": "cy",
    "Camera.k1": "k1", "Camera.k2": "k2", "Camera.p1": "p1", "Camera.p2": "p2",
    "Camera.k3": "k3", "Camera.width": "width", "Camera.height": "height",
    "DepthMapFactor": "depth_scale",
}
_YAML_LINE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*:\s*(.*?)\s*$")


def parse_camera_yaml(text: str, source: str = "<camera yaml>") -> Camera:
    """Parse an OpenCV / ORB-SLAM style camera file (``Camera.fx: 517.3`` ...).

    Only flat ``key: value`` lines are read; other keys are ignored. fx, fy, cx
    and cy are required; distortion defaults to 0, size to 640x480 and
    DepthMapFactor to 5000.
    """
    values: dict[str, float] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line or line.startswith("%") or line == "---":
            continue
        m = _YAML_LINE.match(line)
        if not m:
            continue
        key, token = m.group(1), m.group(2).strip().strip("\"'")
        if key not in _YAML_KEYS:
            continue
        try:
            value = float(token)
        except ValueError:
            raise FormatError(f"{key} is not a number: {token!r}",
                              where=f"{source}:{lineno}") from None
        if not math.isfinite(value):
            raise FormatError(f"{key} is not finite: {token!r}", where=f"{source}:{lineno}")
        values[_YAML_KEYS[key]] = value
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in values]
    if missing:
        raise FormatError(
            "missing " + ", ".join(f"Camera.{k}" for k in missing), where=source,
            hint="an OpenCV/ORB-SLAM camera file needs Camera.fx, fy, cx, cy",
        )
    width, height = values.get("width", 640.0), values.get("height", 480.0)
    if width != int(width) or height != int(height):
        raise FormatError("Camera.width/height must be integers", where=source)
    try:
        return Camera(
            fx=values["fx"], fy=values["fy"], cx=values["cx"], cy=values["cy"],
            dist=(values.get("k1", 0.0), values.get("k2", 0.0), values.get("p1", 0.0),
                  values.get("p2", 0.0), values.get("k3", 0.0)),
            width=int(width), height=int(height),
            depth_scale=values.get("depth_scale", DEFAULT_DEPTH_SCALE),
            name=Path(source).stem if source != "<camera yaml>" else "yaml",
        )
    except CameraError as exc:
        raise FormatError(exc.message, where=source) from None


def load_camera_yaml(path: str | Path) -> Camera:
    """Read a camera YAML file (see ``parse_camera_yaml``)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CameraError("camera file not found", where=path) from None
    except IsADirectoryError:
        raise CameraError("is a folder, expected a camera YAML file", where=path) from None
    except UnicodeDecodeError as exc:
        raise FormatError(f"not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset "
                          f"{exc.start})", where=path) from None
    except OSError as exc:
        raise CameraError(f"cannot read camera file: {exc.strerror or exc}", where=path) from None
    return parse_camera_yaml(text, source=str(path))


_FREIBURG = re.compile(r"freiburg([123])")


def preset_for_folder(folder: str | Path) -> str | None:
    """'fr1' for a ``rgbd_dataset_freiburg1_*`` folder name, etc.; None if unknown."""
    m = _FREIBURG.search(Path(folder).resolve().name)
    return f"fr{m.group(1)}" if m else None


def resolve_camera(spec: str | Camera | None, sequence_dir: str | Path | None = None) -> Camera:
    """Find the camera for a sequence.

    Order: an explicit ``spec`` (preset name or YAML path), then
    ``SEQUENCE_DIR/camera.yaml``, then the ``freiburgN`` preset named by the folder.
    """
    if isinstance(spec, Camera):
        return spec
    if spec:
        if spec in PRESETS:
            return PRESETS[spec]
        path = Path(spec)
        if path.is_file():
            return load_camera_yaml(spec)
        if path.is_dir():
            raise CameraError("is a folder, expected a camera YAML file", where=path,
                              hint="use fr1, fr2, fr3 or the path of a camera YAML file")
        if path.suffix.lower() in (".yaml", ".yml") or len(path.parts) > 1:
            raise CameraError("camera file not found", where=path,
                              hint="use fr1, fr2, fr3 or the path of a camera YAML file")
        raise CameraError(
            f"unknown camera {spec!r}", where="--camera",
            hint="use fr1, fr2, fr3 or the path of a camera YAML file",
        )
    if sequence_dir is not None:
        yaml_path = Path(sequence_dir) / "camera.yaml"
        if yaml_path.is_file():
            return load_camera_yaml(yaml_path)
        preset = preset_for_folder(sequence_dir)
        if preset:
            return PRESETS[preset]
    raise CameraError(
        "cannot tell which camera took this sequence", where=sequence_dir,
        hint="pass --camera fr1|fr2|fr3|FILE.yaml",
    )
