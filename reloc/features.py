"""ORB feature extraction with a frozen, storable configuration.

Keypoints are returned as a float32 array (N, 6) with columns
``x y size angle octave response`` (``KEYPOINT_COLUMNS``); x, y are raw
(distorted) pixel coordinates in OpenCV's convention (0, 0 = centre of the
top-left pixel). Descriptors are (N, 32) uint8 (256-bit rBRIEF).
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

KEYPOINT_COLUMNS = ("x", "y", "size", "angle", "octave", "response")
DESCRIPTOR_BYTES = 32


@dataclass(frozen=True)
class OrbConfig:
    """Parameters of cv2.ORB_create; stored in the map so queries extract the same way."""

    n_features: int = 1000  # maximum keypoints per image (best by score)
    scale_factor: float = 1.2  # pyramid decimation ratio (> 1)
    n_levels: int = 8  # pyramid levels
    edge_threshold: int = 31  # border in pixels where no keypoint is detected (~ patch_size)
    first_level: int = 0  # pyramid level of the source image
    wta_k: int = 2  # points per BRIEF comparison (2 -> Hamming distance)
    score_type: str = "harris"  # "harris" or "fast" keypoint ranking
    patch_size: int = 31  # size of the oriented BRIEF patch
    fast_threshold: int = 20  # FAST intensity threshold

    def __post_init__(self) -> None:
        if self.n_features < 1:
            raise ValueError("n_features must be >= 1")
        if not self.scale_factor > 1.0:
            raise ValueError("scale_factor must be > 1")
        if self.n_levels < 1:
            raise ValueError("n_levels must be >= 1")
        if self.score_type not in ("harris", "fast"):
            raise ValueError("score_type must be 'harris' or 'fast'")
        if self.wta_k != 2:
            raise ValueError("only wta_k=2 (Hamming-comparable descriptors) is supported")

    @property
    def name(self) -> str:
        """Short tag, e.g. ``orb-n1000-l8``."""
        return f"orb-n{self.n_features}-l{self.n_levels}"

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> OrbConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def create(self) -> cv2.ORB:
        return cv2.ORB_create(
            nfeatures=self.n_features,
            scaleFactor=self.scale_factor,
            nlevels=self.n_levels,
            edgeThreshold=self.edge_threshold,
            firstLevel=self.first_level,
            WTA_K=self.wta_k,
            scoreType=cv2.ORB_HARRIS_SCORE if self.score_type == "harris" else cv2.ORB_FAST_SCORE,
            patchSize=self.patch_size,
            fastThreshold=self.fast_threshold,
        )


_local = threading.local()


def _detector(config: OrbConfig) -> cv2.ORB:
    cache = getattr(_local, "orbs", None)
    if cache is None:
        cache = _local.orbs = {}
    orb = cache.get(config)
    if orb is None:
        orb = cache[config] = config.create()
    return orb


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grayscale view of a BGR, BGRA or gray image."""
    if image.ndim == 2:
        return image
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def extract(image: np.ndarray, config: OrbConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """ORB keypoints and descriptors of an image (gray or BGR, uint8).

    Returns keypoints (N, 6) float32 (``KEYPOINT_COLUMNS``) and descriptors
    (N, 32) uint8; N may be 0.
    """
    config = config or OrbConfig()
    gray = to_gray(image)
    kps, desc = _detector(config).detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 6), np.float32), np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    arr = np.array(
        [(k.pt[0], k.pt[1], k.size, k.angle, k.octave, k.response) for k in kps], dtype=np.float32
    )
    return arr, np.ascontiguousarray(desc, dtype=np.uint8)
