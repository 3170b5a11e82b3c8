"""Localizing one image file against a map, the whole ``reloc query`` pipeline in one
call (``localize_image``); ``load_localizer`` (``localize``) and ``load_map``
(``mapset``) open the map once for many images."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from reloc.features.orb import to_gray
from reloc.io.images import read_gray, read_registered_depth
from reloc.io.names import timestamp_from_name
from reloc.localization.localize import Localization, LocalizeConfig, QueryInput
from reloc.localization.mapset import load_map


def localize_image(image: str | Path | np.ndarray, localizer: Any, *,
                   config: LocalizeConfig | None = None, depth: str | Path | None = None,
                   gt_t_world_cam: np.ndarray | None = None) -> Localization:
    """Localize one image against a map: the whole ``reloc query`` pipeline.

    image: a file path (read as gray, checked against the camera's size) or a uint8
    array (gray or BGR); localizer: a ``Localizer`` or ``reloc.localization.mapset.MapSet``, or the
    path of a map or map set (loaded with ``config``; load it once with
    ``load_localizer`` or ``reloc.load_map`` for many images); depth: the
    query's depth PNG, for the distance to the scene; gt_t_world_cam: the true pose
    (7,), for the errors in ``Localization.gt``. Returns the ``Localization``
    (``status`` "localized" or "no_match", ``t_world_cam`` tx ty tz qx qy qz qw).
    """
    if isinstance(localizer, (str, Path)):
        localizer = load_map(localizer, config)
    elif config is not None and config != localizer.config:
        raise ValueError("config differs from the given Localizer's config")
    size = (localizer.camera.width, localizer.camera.height)
    name, stamp = "", None
    if isinstance(image, (str, Path)):
        name, stamp = str(image), timestamp_from_name(image)
        gray = read_gray(image, expected_size=size)
    else:
        gray = to_gray(np.asarray(image))
    depth_raw = (read_registered_depth(depth, localizer.camera) if depth is not None
                 else None)
    return localizer.localize(QueryInput(gray, name=name, timestamp_s=stamp, depth_raw=depth_raw,
                                         gt_t_world_cam=gt_t_world_cam))
