"""reloc: relocalization and place recognition against an ORB map of a TUM RGB-D sequence.

The entry points (imported on first use, so ``import reloc`` stays light)::

    import reloc
    reloc.build_map("rgbd_dataset_freiburg1_xyz", "fr1.h5", holdout_every=5)
    localizer = reloc.load_localizer("fr1.h5")
    result = reloc.localize_image("query.png", localizer)
    print(result.status, result.t_world_cam)  # tx ty tz qx qy qz qw (camera to world)

``reloc.evaluate(sequence_dir, map)`` measures a map on frames with ground truth;
``LocalizeConfig`` and ``OrbConfig`` hold the settings of queries and of map building;
``reloc.load_map`` opens a map or a map set (``MapSet``, several maps queried as one);
``reloc.Tracker(localizer)`` localizes a camera stream frame by frame (``Tracker.track``).
"""

from __future__ import annotations

import importlib
import logging
from typing import TYPE_CHECKING, Any

from reloc._version import __version__
from reloc.core.errors import (
    CameraError,
    EvaluationError,
    FormatError,
    ImageError,
    MapError,
    PoseCheckError,
    RelocError,
    SchedulerError,
    SequenceError,
    ServiceError,
)

if TYPE_CHECKING:
    from reloc.build.builder import BuildReport, build_map
    from reloc.core.camera import Camera
    from reloc.distributed.cluster import load_map
    from reloc.evaluation.evaluator import EvaluationResult, evaluate
    from reloc.features.orb import OrbConfig
    from reloc.localization.entry import localize_image
    from reloc.localization.localize import (
        Localization,
        LocalizeConfig,
        Localizer,
        load_localizer,
    )
    from reloc.localization.mapset import MapSet
    from reloc.localization.tracker import TrackConfig, TrackedFrame, Tracker
    from reloc.service.client import ServiceClient

logging.getLogger(__name__).addHandler(logging.NullHandler())

_LAZY = {
    "build_map": "reloc.build.builder", "BuildReport": "reloc.build.builder",
    "load_localizer": "reloc.localization.localize",
    "localize_image": "reloc.localization.entry",
    "Localizer": "reloc.localization.localize",
    "LocalizeConfig": "reloc.localization.localize",
    "Localization": "reloc.localization.localize",
    "evaluate": "reloc.evaluation.evaluator", "EvaluationResult": "reloc.evaluation.evaluator",
    "OrbConfig": "reloc.features.orb", "Camera": "reloc.core.camera",
    "ServiceClient": "reloc.service.client",
    "MapSet": "reloc.localization.mapset", "load_map": "reloc.distributed.cluster",
    "Tracker": "reloc.localization.tracker", "TrackConfig": "reloc.localization.tracker",
    "TrackedFrame": "reloc.localization.tracker",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'reloc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "__version__",
    "build_map",
    "BuildReport",
    "load_localizer",
    "localize_image",
    "Localizer",
    "LocalizeConfig",
    "Localization",
    "load_map",
    "MapSet",
    "Tracker",
    "TrackConfig",
    "TrackedFrame",
    "evaluate",
    "EvaluationResult",
    "OrbConfig",
    "Camera",
    "ServiceClient",
    "RelocError",
    "FormatError",
    "SequenceError",
    "ImageError",
    "CameraError",
    "MapError",
    "PoseCheckError",
    "EvaluationError",
    "ServiceError",
    "SchedulerError",
]
