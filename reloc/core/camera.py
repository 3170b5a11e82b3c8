"""Camera models: pinhole intrinsics plus OpenCV radial-tangential distortion.

Conventions: pixels as in OpenCV ((0, 0) is the centre of the top-left pixel, x right,
y down); the camera frame is OpenCV's (x right, y down, z forward); ``dist`` is
OpenCV's (k1, k2, p1, p2, k3). TUM depth is registered to the *raw* (distorted) colour
image: depth is read at the raw keypoint pixel, geometry uses undistorted coordinates.
Unregistered depth (7-Scenes, ScanNet) has a ``DepthCamera`` (intrinsics, size,
``T_color_depth``), warped into the raw colour image by ``Camera.register_depth``.

Presets: ``fr1``..``fr3`` (TUM's published Kinect intrinsics) and ``7scenes`` (the
calibration the DSAC*/ACE 7-Scenes scripts use). ``resolve_camera``: ``--camera``,
else ``camera.yaml`` in the folder, else the folder layout's camera, else the
``freiburgN`` preset of the folder name. Camera files (ORB-SLAM2/3 or OpenCV layout,
optional ``Depth.*`` keys) are read with ``cv2.FileStorage``; see ``parse_camera_yaml``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from reloc.core.errors import CameraError, FormatError

logger = logging.getLogger(__name__)

DEFAULT_DEPTH_SCALE = 5000.0  # TUM: depth PNG value per metre
IDENTITY_4X4 = (1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)


@dataclass(frozen=True)
class DepthCamera:
    """The depth sensor of a camera whose depth images are not registered to colour.

    fx fy cx cy: pinhole intrinsics of the depth images (pixels, no distortion);
    width, height: their size; T_color_depth: 4x4 row-major (16 values), metres,
    X_color = T_color_depth @ X_depth.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 640
    height: int = 480
    T_color_depth: tuple[float, ...] = IDENTITY_4X4

    def __post_init__(self) -> None:
        from reloc.core.geometry import rigidity_problem

        if not all(math.isfinite(float(v)) for v in (self.fx, self.fy, self.cx, self.cy)):
            raise CameraError("depth camera has a non-finite parameter")
        if self.fx <= 0 or self.fy <= 0 or self.width <= 0 or self.height <= 0:
            raise CameraError("depth camera: focal lengths and size must be > 0")
        if len(self.T_color_depth) != 16:
            raise CameraError("depth camera: T_color_depth needs 16 values (4x4)")
        problem = rigidity_problem(np.asarray(self.T_color_depth, np.float64))
        if problem:
            raise CameraError(f"depth camera: T_color_depth {problem[0]}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def T_color_depth_4x4(self) -> np.ndarray:
        return np.asarray(self.T_color_depth, np.float64).reshape(4, 4)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["T_color_depth"] = list(self.T_color_depth)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> DepthCamera:
        return cls(fx=float(d["fx"]), fy=float(d["fy"]), cx=float(d["cx"]), cy=float(d["cy"]),
                   width=int(d["width"]), height=int(d["height"]),
                   T_color_depth=tuple(float(v) for v in d["T_color_depth"]))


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
    depth_camera: DepthCamera | None = None  # None: depth registered to the raw colour image
    depth_invalid: int = 0  # a depth value meaning no reading besides 0 (7-Scenes: 65535)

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
        if not 0 <= self.depth_invalid <= 65535:
            raise CameraError(f"camera '{self.name}': depth_invalid must lie in 0..65535")

    @property
    def depth_size(self) -> tuple[int, int]:
        """(width, height) of the depth images as stored."""
        d = self.depth_camera
        return (self.width, self.height) if d is None else (d.width, d.height)

    @property
    def depth_is_registered(self) -> bool:
        """True when depth images need no warp: no depth camera, or one equal to the
        colour camera (same K and size, identity extrinsic) and no distortion."""
        d = self.depth_camera
        return d is None or (
            (d.fx, d.fy, d.cx, d.cy, d.width, d.height)
            == (self.fx, self.fy, self.cx, self.cy, self.width, self.height)
            and d.T_color_depth == IDENTITY_4X4 and not self.is_distorted)

    def register_depth(self, depth_raw: np.ndarray) -> np.ndarray:
        """A depth image as stored (uint16, ``depth_size``) -> uint16 (height, width)
        registered to the raw colour image, same units, 0 = no reading.

        ``depth_invalid`` values become 0. With a ``depth_camera`` each valid depth pixel
        is back-projected with its intrinsics, moved by ``T_color_depth`` into the
        colour frame, projected (and distorted) into the colour image and splatted to the
        nearest pixel (a k x k block when the colour image is k times finer); where
        several land, the nearest to the camera wins (z-buffer).
        """
        raw = np.asarray(depth_raw)
        if self.depth_invalid:
            raw = np.where(raw == self.depth_invalid, 0, raw).astype(np.uint16)
        if self.depth_is_registered:
            return raw
        d = self.depth_camera
        assert d is not None
        v, u = np.nonzero(raw)
        z = raw[v, u].astype(np.float64) / self.depth_scale
        pts = np.stack([(u - d.cx) / d.fx * z, (v - d.cy) / d.fy * z, z], axis=1)
        T = d.T_color_depth_4x4
        pts = pts @ T[:3, :3].T + T[:3, 3]
        pts = pts[pts[:, 2] > 1e-6]
        uv = self.distort_points(self.project(pts))
        col, row = np.rint(uv[:, 0]).astype(np.int64), np.rint(uv[:, 1]).astype(np.int64)
        k = math.ceil(max(self.fx / d.fx, self.fy / d.fy) - 1e-9)
        k += 1 - k % 2  # odd, >= 1
        zbuf = np.full(self.width * self.height, np.inf)
        for dr in range(-(k // 2), k // 2 + 1):
            for dc in range(-(k // 2), k // 2 + 1):
                r, c = row + dr, col + dc
                ok = (r >= 0) & (r < self.height) & (c >= 0) & (c < self.width)
                np.minimum.at(zbuf, r[ok] * self.width + c[ok], pts[ok, 2])
        units = np.rint(zbuf * self.depth_scale)
        out = np.where(np.isfinite(units) & (units < 65536), units, 0)
        return out.astype(np.uint16).reshape(self.height, self.width)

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
        if self.depth_camera is None:  # maps of cameras with registered depth stay as before
            del d["depth_camera"], d["depth_invalid"]
        else:
            d["depth_camera"] = self.depth_camera.to_dict()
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
                depth_camera=(DepthCamera.from_dict(d["depth_camera"])
                              if d.get("depth_camera") else None),
                depth_invalid=int(d.get("depth_invalid", 0)),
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
    # 7-Scenes Kinect as the DSAC*/ACE setup_7scenes.py scripts model it: colour f = 525,
    # depth f = 585 (the dataset page), principal points at the image centre, no
    # distortion, depth -> colour from the LIRIS Kinect calibration; mm, 65535 = none.
    "7scenes": Camera(525.0, 525.0, 320.0, 240.0, (0.0, 0.0, 0.0, 0.0, 0.0), 640, 480,
                      1000.0, "7scenes",
                      depth_camera=DepthCamera(585.0, 585.0, 320.0, 240.0, 640, 480, (
                          9.9996518012567637e-01, 2.6765126468950343e-03,
                          -7.9041012313000904e-03, -2.5558943178152542e-02,
                          -2.7409311281316700e-03, 9.9996302803027592e-01,
                          -8.1504520778013286e-03, 1.0109636268061706e-04,
                          7.8819942130445332e-03, 8.1718328771890631e-03,
                          9.9993554558014031e-01, 2.0318321729487039e-03,
                          0.0, 0.0, 0.0, 1.0)),
                      depth_invalid=65535),
}

# -------------------------------------------------------------------------- camera files

_HINT_KEYS = ("a camera file needs Camera.fx, fy, cx, cy (ORB-SLAM2), Camera1.fx, fy, cx, cy "
              "with Camera.type \"PinHole\" (ORB-SLAM3) or camera_matrix (OpenCV calibration)")
_HINT_SYNTAX = "expected an OpenCV FileStorage file: YAML, or OpenCV's XML or JSON"
_INTRINSICS = ("fx", "fy", "cx", "cy")
_DIST = ("k1", "k2", "p1", "p2", "k3")
# the sizes OpenCV's calibrateCamera writes: (k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]])
_OPENCV_DIST_SIZES = (4, 5, 8, 12, 14)
_ROS_DIST_MODELS = ("plumb_bob", "rational_polynomial")
_PARSE_LINE = re.compile(r"\((\d+)\):\s")


class _CameraFile:
    """A camera file read by ``cv2.FileStorage`` (YAML, or OpenCV's XML / JSON).

    The values come from FileStorage only; the text is kept to name the line of a
    key in error messages.
    """

    def __init__(self, text: str, source: str):
        self.text, self.source = text.lstrip("\ufeff"), source
        body, shift = _with_yaml_header(self.text)
        flags = cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY
        try:
            self._fs = cv2.FileStorage(body, flags)
            root = self._fs.root()
            keys = list(root.keys()) if root.isMap() else []
        except (cv2.error, SystemError, UnicodeError) as exc:
            raise _storage_error(exc, source, shift) from None
        if not root.isMap() and not root.isNone():
            raise FormatError("expected 'key: value' pairs at the top level", where=source,
                              hint=_HINT_KEYS)
        seen: set[str] = set()
        for key in keys:
            if key in seen:
                lines = self._lines(key)
                at = f" (lines {', '.join(map(str, lines))})" if len(lines) > 1 else ""
                raise FormatError(f"{key} is given more than once{at}",
                                  where=f"{source}:{lines[-1]}" if lines else source)
            seen.add(key)
        self.keys = seen

    def _lines(self, key: str) -> list[int]:
        """Line numbers where ``key`` is defined (YAML ``key:``, JSON ``"key":``, XML ``<key>``)."""
        k = re.escape(key)
        pattern = re.compile(rf"^\s*(?:[\"']?{k}[\"']?\s*:|<{k}[\s>/])")
        return [n for n, line in enumerate(self.text.splitlines(), start=1)
                if pattern.match(line)]

    def where(self, key: str) -> str:
        """``file:line`` of ``key``, or the file when the line cannot be told."""
        lines = self._lines(key)
        return f"{self.source}:{lines[0]}" if lines else self.source

    def node(self, key: str):
        return self._fs.getNode(key)

    def number(self, key: str) -> float | None:
        """The finite number at ``key``; None when the key is absent."""
        if key not in self.keys:
            return None
        node = self.node(key)
        if node.isInt() or node.isReal():
            value = float(node.real())
        elif node.isString():
            token = node.string()
            try:
                value = float(token)
            except ValueError:
                raise FormatError(f"{key} is not a number: {token!r}",
                                  where=self.where(key)) from None
        else:
            raise FormatError(f"{key} is not a number but {_node_kind(node)}",
                              where=self.where(key))
        if not math.isfinite(value):
            raise FormatError(f"{key} is not finite: {value}", where=self.where(key))
        return value

    def string(self, key: str) -> str | None:
        if key not in self.keys:
            return None
        node = self.node(key)
        if not node.isString():
            raise FormatError(f"{key} must be a string, not {_node_kind(node)}",
                              where=self.where(key))
        return node.string()

    def matrix(self, key: str) -> np.ndarray:
        """An ``!!opencv-matrix`` (or a ROS-style ``{rows, cols, data}`` map) as float64."""
        node, where = self.node(key), self.where(key)
        shape_hint = f"{key} must be an !!opencv-matrix with rows, cols and data"
        if not node.isMap():
            raise FormatError(f"{shape_hint}, not {_node_kind(node)}", where=where)
        dims = []
        for part in ("rows", "cols"):
            sub = node.getNode(part)
            if not sub.isInt() or sub.real() < 1:
                raise FormatError(f"{key}: {part} must be a positive integer", where=where)
            dims.append(int(sub.real()))
        data = node.getNode("data")
        if not data.isSeq():
            raise FormatError(f"{key}: data must be a list of numbers", where=where)
        values = []
        for i in range(data.size()):
            item = data.at(i)
            if not (item.isInt() or item.isReal()):
                shown = repr(item.string()) if item.isString() else _node_kind(item)
                raise FormatError(f"{key}: data[{i}] is not a number: {shown}", where=where)
            values.append(float(item.real()))
        rows, cols = dims
        if len(values) != rows * cols:
            raise FormatError(f"{key}: {len(values)} data values for a {rows}x{cols} matrix",
                              where=where)
        if not all(math.isfinite(v) for v in values):
            raise FormatError(f"{key} holds a non-finite value", where=where)
        return np.asarray(values, np.float64).reshape(rows, cols)


def _with_yaml_header(text: str) -> tuple[str, int]:
    """Text for FileStorage and how many lines were put in front of it.

    Some OpenCV versions read YAML from memory only after a ``%YAML`` directive;
    it is added when the first line with content is not one (nor XML or JSON).
    """
    for line in text.splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.startswith(("%", "<", "{")):
            return text, 0
        break
    return "%YAML:1.0\n" + text, 1


def _storage_error(exc: BaseException, source: str, shift: int) -> FormatError:
    """One clean line from what FileStorage raised (it may be wrapped in a SystemError)."""
    if isinstance(exc, UnicodeError):
        return FormatError("not valid text for OpenCV's FileStorage", where=source)
    cause = exc.__cause__ if isinstance(exc, SystemError) and exc.__cause__ else exc
    text = " ".join(str(cause).split())
    text = text.split(" error: ", 1)[-1]  # drop "OpenCV(x.y) path/file.cpp:N:"
    text = re.sub(r"^\(-?\d+:[^)]*\)\s*", "", text)  # and "(-212:Parsing error)"
    # a parse error reads "<name>(LINE): what" (OpenCV 5 puts it in the function name,
    # OpenCV 4 before "in function '...'"); <name> may be the buffer itself: take the last
    found = list(_PARSE_LINE.finditer(text))
    if found:
        m = found[-1]
        what = re.sub(r"(?:'|\s+in function\s+'[^']*')\s*$", "", text[m.end():]).strip()
        lineno = max(1, int(m.group(1)) - shift)
        return FormatError(f"cannot parse: {what or 'syntax error'}",
                           where=f"{source}:{lineno}", hint=_HINT_SYNTAX)
    if len(text) > 200:
        text = text[:197] + "..."
    return FormatError(f"cannot parse (OpenCV: {text})", where=source, hint=_HINT_SYNTAX)


def _node_kind(node) -> str:
    if node.isMap():
        return "a map"
    if node.isSeq():
        return "a list"
    if node.isNone():
        return "empty"
    return "a string" if node.isString() else "a number"


def _integer(doc: _CameraFile, key: str, pair: str, default: int) -> int:
    value = doc.number(key)
    if value is None:
        return default
    if value != int(value):
        raise FormatError(f"{pair} must be integers: {key} is {value}", where=doc.where(key))
    return int(value)


def _depth_scale(doc: _CameraFile) -> float:
    given = [k for k in ("DepthMapFactor", "RGBD.DepthMapFactor") if k in doc.keys]
    if len(given) == 2:
        raise FormatError("both DepthMapFactor (ORB-SLAM2) and RGBD.DepthMapFactor (ORB-SLAM3) "
                          "are given", where=doc.where(given[1]), hint="keep one")
    value = doc.number(given[0]) if given else None
    return DEFAULT_DEPTH_SCALE if value is None else value


def _orbslam_values(doc: _CameraFile) -> dict[str, Any]:
    """ORB-SLAM2 (``Camera.fx``) or ORB-SLAM3 (``Camera1.fx``, ``Camera.type``) keys."""
    orb3 = "File.version" in doc.keys or any(k.startswith("Camera1.") for k in doc.keys)
    prefix = "Camera1." if orb3 else "Camera."
    if orb3:
        old = [f"Camera.{k}" for k in (*_INTRINSICS, *_DIST) if f"Camera.{k}" in doc.keys]
        if old:
            raise FormatError(f"{old[0]} (ORB-SLAM2) in a file with ORB-SLAM3 Camera1.* keys",
                              where=doc.where(old[0]), hint=f"write it as Camera1.{old[0][7:]}")
    cam_type = doc.string("Camera.type")
    if cam_type not in (None, "PinHole", "Rectified"):
        raise CameraError(f"Camera.type {cam_type!r} is not supported",
                          where=doc.where("Camera.type"),
                          hint="reloc models pinhole cameras with OpenCV distortion k1 k2 p1 p2 "
                          "k3: Camera.type \"PinHole\" or \"Rectified\"")
    for key in ("Camera.newWidth", "Camera.newHeight"):
        if key in doc.keys:
            raise CameraError(f"{key}: resizing the images is not supported",
                              where=doc.where(key), hint="give the intrinsics of the images "
                              "as they are stored, without Camera.newWidth/newHeight")
    missing = [prefix + k for k in _INTRINSICS if prefix + k not in doc.keys]
    if missing:
        raise FormatError("missing " + ", ".join(missing), where=doc.source, hint=_HINT_KEYS)
    values: dict[str, Any] = {k: doc.number(prefix + k) for k in _INTRINSICS}
    dist_keys = [prefix + k for k in _DIST if prefix + k in doc.keys]
    if cam_type == "Rectified" and dist_keys:
        # ORB-SLAM3 ignores distortion of a "Rectified" camera; reloc does not guess
        raise CameraError(f"{dist_keys[0]} is given for a Camera.type \"Rectified\" camera, "
                          "whose images are undistorted", where=doc.where(dist_keys[0]),
                          hint="use Camera.type \"PinHole\" for a distorted camera, or "
                          "remove the distortion keys")
    values["dist"] = tuple(doc.number(prefix + k) or 0.0 for k in _DIST)
    values["width"] = _integer(doc, "Camera.width", "Camera.width/height", 640)
    values["height"] = _integer(doc, "Camera.height", "Camera.width/height", 480)
    return values


def _opencv_values(doc: _CameraFile) -> dict[str, Any]:
    """An OpenCV calibration file: ``camera_matrix``, ``distortion_coefficients``,
    ``image_width``, ``image_height`` (also ROS camera_info YAML)."""
    for key in sorted(doc.keys):
        if key.startswith(("Camera.", "Camera1.")) and key.split(".", 1)[1] in (
                *_INTRINSICS, *_DIST):
            raise FormatError(f"{key} (ORB-SLAM) in a file with an OpenCV camera_matrix",
                              where=doc.where(key), hint="give the camera one way")
    if "camera_matrix" not in doc.keys:
        raise FormatError("missing camera_matrix", where=doc.source, hint=_HINT_KEYS)
    if doc.number("fisheye_model") not in (None, 0.0):
        raise CameraError("fisheye_model is set: the fisheye model is not supported",
                          where=doc.where("fisheye_model"),
                          hint="calibrate with OpenCV's pinhole model (k1 k2 p1 p2 k3)")
    model = doc.string("distortion_model")
    if model is not None and model not in _ROS_DIST_MODELS:
        raise CameraError(f"distortion_model {model!r} is not supported",
                          where=doc.where("distortion_model"),
                          hint="use " + " or ".join(_ROS_DIST_MODELS))
    K = doc.matrix("camera_matrix")
    where = doc.where("camera_matrix")
    if K.shape != (3, 3):
        raise FormatError(f"camera_matrix is {K.shape[0]}x{K.shape[1]}, expected 3x3",
                          where=where)
    if K[0, 1] != 0.0:
        raise CameraError(f"camera_matrix has skew {K[0, 1]:g} (row 1, column 2)", where=where,
                          hint="reloc's pinhole model has no skew; calibrate without it")
    if K[1, 0] != 0.0 or K[2, 0] != 0.0 or K[2, 1] != 0.0 or K[2, 2] != 1.0:
        raise FormatError("camera_matrix is not an intrinsic matrix [[fx 0 cx] [0 fy cy] "
                          "[0 0 1]]", where=where)
    values: dict[str, Any] = {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                              "dist": (0.0,) * 5}
    if "distortion_coefficients" in doc.keys:
        d = doc.matrix("distortion_coefficients")
        where = doc.where("distortion_coefficients")
        if min(d.shape) != 1 or d.size not in _OPENCV_DIST_SIZES:
            raise FormatError(f"distortion_coefficients is {d.shape[0]}x{d.shape[1]}; expected "
                              "1xN or Nx1 with N in " + ", ".join(map(str, _OPENCV_DIST_SIZES)),
                              where=where)
        d = d.ravel()
        if np.any(d[5:] != 0.0):
            raise CameraError(f"distortion_coefficients has {np.count_nonzero(d[5:])} non-zero "
                              f"coefficient(s) after the 5th (of {d.size})", where=where,
                              hint="reloc models k1 k2 p1 p2 k3 only; calibrate without the "
                              "rational, thin-prism or tilt terms")
        values["dist"] = tuple(float(v) for v in np.pad(d[:5], (0, 5 - min(5, d.size))))
    values["width"] = _integer(doc, "image_width", "image_width/height", 640)
    values["height"] = _integer(doc, "image_height", "image_width/height", 480)
    return values


_DEPTH_KEYS = ("Depth.fx", "Depth.fy", "Depth.cx", "Depth.cy")


def _depth_values(doc: _CameraFile, width: int, height: int) -> dict[str, Any]:
    """The optional ``Depth.*`` keys: a depth sensor not registered to the colour camera."""
    out: dict[str, Any] = {"depth_invalid": 0, "depth_camera": None}
    if "Depth.invalid" in doc.keys:
        out["depth_invalid"] = _integer(doc, "Depth.invalid", "Depth.invalid", 0)
        if not 0 <= out["depth_invalid"] <= 65535:
            raise FormatError("Depth.invalid must lie in 0..65535",
                              where=doc.where("Depth.invalid"))
    given = [k for k in _DEPTH_KEYS if k in doc.keys]
    others = [k for k in ("Depth.width", "Depth.height", "Depth.T_color_depth") if k in doc.keys]
    if not given:
        if others:
            raise FormatError(f"{others[0]} without Depth.fx, fy, cx, cy",
                              where=doc.where(others[0]), hint="give the depth intrinsics too")
        return out
    missing = [k for k in _DEPTH_KEYS if k not in doc.keys]
    if missing:
        raise FormatError("missing " + ", ".join(missing), where=doc.where(given[0]),
                          hint="the depth intrinsics need Depth.fx, fy, cx and cy")
    T = IDENTITY_4X4
    if "Depth.T_color_depth" in doc.keys:
        M = doc.matrix("Depth.T_color_depth")
        if M.shape != (4, 4):
            raise FormatError(f"Depth.T_color_depth is {M.shape[0]}x{M.shape[1]}, expected 4x4",
                              where=doc.where("Depth.T_color_depth"))
        T = tuple(float(v) for v in M.ravel())
    try:
        out["depth_camera"] = DepthCamera(
            *(float(doc.number(k)) for k in _DEPTH_KEYS),  # type: ignore[arg-type]
            width=_integer(doc, "Depth.width", "Depth.width/height", width),
            height=_integer(doc, "Depth.height", "Depth.width/height", height),
            T_color_depth=T)
    except CameraError as exc:
        raise FormatError(exc.message, where=doc.where(given[0])) from None
    return out


def parse_camera_yaml(text: str, source: str = "<camera yaml>") -> Camera:
    """Parse a camera file with ``cv2.FileStorage``; three layouts are accepted.

    * ORB-SLAM2: ``Camera.fx``, ``Camera.fy``, ``Camera.cx``, ``Camera.cy`` (required),
      ``Camera.k1 k2 p1 p2 k3``, ``Camera.width``, ``Camera.height``, ``DepthMapFactor``.
    * ORB-SLAM3: the same with ``Camera1.`` for the intrinsics and distortion,
      ``Camera.type`` "PinHole" (or "Rectified": no distortion; other models are
      refused), ``RGBD.DepthMapFactor``.
    * OpenCV calibration (also ROS camera_info): ``camera_matrix`` (3x3
      ``!!opencv-matrix``), ``distortion_coefficients`` (1xN or Nx1, N = 4, 5, 8,
      12, 14; terms after k3 must be 0), ``image_width``, ``image_height``.

    Depth not registered to colour (any layout): ``Depth.fx``, ``Depth.fy``,
    ``Depth.cx``, ``Depth.cy`` (all or none), ``Depth.width``, ``Depth.height``
    (default: the colour size), ``Depth.T_color_depth`` (4x4 ``!!opencv-matrix``,
    depth -> colour, metres; default identity); ``Depth.invalid``: a depth value
    meaning no reading besides 0 (7-Scenes: 65535).

    Other keys are ignored. Distortion defaults to 0, size to 640x480 and the depth
    scale to 5000. The ``%YAML:1.0`` header is optional. Every problem raises
    ``FormatError`` or ``CameraError`` naming the file (and line, where known).
    """
    doc = _CameraFile(text, source)
    opencv = "camera_matrix" in doc.keys or "distortion_coefficients" in doc.keys
    values = _opencv_values(doc) if opencv else _orbslam_values(doc)
    values.update(_depth_values(doc, values["width"], values["height"]))
    try:
        return Camera(
            fx=float(values["fx"]), fy=float(values["fy"]), cx=float(values["cx"]),
            cy=float(values["cy"]), dist=values["dist"], width=values["width"],
            height=values["height"], depth_scale=_depth_scale(doc),
            name=Path(source).stem if source != "<camera yaml>" else "yaml",
            depth_camera=values["depth_camera"], depth_invalid=values["depth_invalid"],
        )
    except CameraError as exc:
        raise FormatError(exc.message, where=source) from None


def load_camera_yaml(path: str | Path) -> Camera:
    """Read a camera file (UTF-8 text; see ``parse_camera_yaml``)."""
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
_HINT_SPEC = "use " + ", ".join(PRESETS) + " or the path of a camera YAML file"


def preset_for_folder(folder: str | Path) -> str | None:
    """'fr1' for a ``rgbd_dataset_freiburg1_*`` folder name, etc.; None if unknown."""
    m = _FREIBURG.search(Path(folder).resolve().name)
    return f"fr{m.group(1)}" if m else None


def resolve_camera(spec: str | Camera | None, sequence_dir: str | Path | None = None,
                   layout_camera: Camera | None = None) -> Camera:
    """Find the camera for a sequence.

    Order: an explicit ``spec`` (preset name or YAML path), then
    ``SEQUENCE_DIR/camera.yaml``, then ``layout_camera`` (the camera a folder layout
    implies: 7-Scenes' preset, ScanNet's intrinsic files), then the ``freiburgN``
    preset named by the folder.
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
                              hint=_HINT_SPEC)
        if path.suffix.lower() in (".yaml", ".yml") or len(path.parts) > 1:
            raise CameraError("camera file not found", where=path,
                              hint=_HINT_SPEC)
        raise CameraError(
            f"unknown camera {spec!r}", where="--camera",
            hint=_HINT_SPEC,
        )
    if sequence_dir is not None:
        yaml_path = Path(sequence_dir) / "camera.yaml"
        if yaml_path.is_file():
            return load_camera_yaml(yaml_path)
    if layout_camera is not None:
        return layout_camera
    if sequence_dir is not None:
        preset = preset_for_folder(sequence_dir)
        if preset:
            return PRESETS[preset]
    raise CameraError(
        "cannot tell which camera took this sequence", where=sequence_dir,
        hint="pass --camera " + "|".join(PRESETS) + "|FILE.yaml",
    )
