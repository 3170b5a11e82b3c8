"""Map sets: several ordinary map files (shards) queried as one map.

A map set is a folder of map files (``*.h5``, in name order; hidden files ignored) or a
manifest ``NAME.mapset.json``: ``{"maps": ["a.h5", "b.h5"]}`` with paths relative to the
manifest's folder. Its shards must share the ORB settings; each keeps its own frames,
recordings, cameras and retrieval index.

``MapSet.localize`` extracts the query's features once, retrieves the top-K candidates
of every shard's index, pools them by votes (ties: earlier shard first), keeps the top K
overall and runs the remaining stages of ``Localizer.conclude``, each candidate matched
and verified by the shard that owns it. The answer names the best view's shard
(``best_frame.shard``); ``Localization.best_frame`` numbers the frames of the whole set
(the shards' frames in order), as ``MapSet.data`` (a ``catalog``: frames, held-out frames
and recordings of all shards, no features) does.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from reloc.core.camera import Camera
from reloc.core.errors import MapError
from reloc.core.timing import Stopwatch
from reloc.features.orb import OrbConfig
from reloc.localization.localize import (
    Localization,
    LocalizeConfig,
    Localizer,
    QueryInput,
    load_localizer,
)
from reloc.mapfile.mapdb import Features, FrameTable, MapData, describe_map, map_info, read_map
from reloc.retrieval.matching import Candidate

MANIFEST_SUFFIX = ".mapset.json"


def is_map_set(path: str | Path) -> bool:
    """True for a folder or a ``*.mapset.json`` manifest (what ``shard_paths`` reads)."""
    path = Path(path)
    return path.is_dir() or path.name.endswith(MANIFEST_SUFFIX)


def shard_paths(path: str | Path) -> list[Path]:
    """The map files of a map set, in order; raises MapError for an empty or bad set."""
    path = Path(path)
    if path.is_dir():
        maps = sorted(p for p in path.iterdir()
                      if p.suffix == ".h5" and not p.name.startswith(".") and p.is_file())
    else:
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise MapError("map set manifest not found", where=path) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise MapError(f"cannot read map set manifest: {exc}", where=path) from None
        except json.JSONDecodeError as exc:
            raise MapError(f"map set manifest is not JSON ({exc.msg})",
                           where=f"{path}:{exc.lineno}") from None
        if not isinstance(doc, dict) or not isinstance(doc.get("maps"), list) \
                or not all(isinstance(m, str) for m in doc["maps"]):
            raise MapError('map set manifest must be {"maps": ["a.h5", ...]}', where=path)
        maps = [path.parent / m for m in doc["maps"]]
        seen = {str(m.resolve()) for m in maps}
        if len(seen) != len(maps):
            raise MapError("map set manifest lists a map twice", where=path)
    if not maps:
        raise MapError("is a folder holding no map files (*.h5): neither a map nor a map set"
                       if path.is_dir() else "map set manifest lists no maps", where=path,
                       hint="build a map, or shards with reloc build-map ... --shards")
    return maps


def catalog(data: MapData) -> MapData:
    """``data`` without its features and index (``feature_offsets`` kept): the frames,
    held-out frames, recordings and settings, small enough to send between processes."""
    return dataclasses.replace(data, features=Features.concatenate([]), index_blob=None,
                               index_arrays=None)


def write_manifest(path: str | Path, maps: list[str | Path]) -> Path:
    """Write a ``*.mapset.json`` manifest listing ``maps`` (relative to its folder when
    they lie below it)."""
    path = Path(path)
    if not path.name.endswith(MANIFEST_SUFFIX):
        raise ValueError(f"a manifest's name ends with {MANIFEST_SUFFIX}")
    rel = []
    for m in maps:
        m = Path(m).resolve()
        try:
            rel.append(str(m.relative_to(path.parent.resolve())))
        except ValueError:
            rel.append(str(m))
    path.write_text(json.dumps({"maps": rel}, indent=2) + "\n", encoding="utf-8")
    return path


def shard_name(path: Path) -> str:
    return path.stem


def check_compatible(orb_configs: list[OrbConfig], paths: list[Path]) -> None:
    """Raises MapError naming the first shard whose ORB settings differ from the first's."""
    for orb, p in zip(orb_configs[1:], paths[1:], strict=True):
        if orb != orb_configs[0]:
            raise MapError(f"shard's ORB settings {orb.name} differ from {paths[0].name}'s "
                           f"{orb_configs[0].name}", where=p,
                           hint="a map set's shards must be built with the same ORB options")


def pool_candidates(per_shard: list[list[tuple[Localizer, Candidate]]], top_k: int
                    ) -> list[tuple[Localizer, Candidate]]:
    """The ``top_k`` candidates with most votes over all shards (each list best first;
    ties: the earlier shard, then its own order)."""
    flat = [oc for cands in per_shard for oc in cands]
    flat.sort(key=lambda oc: -oc[1].votes)  # stable
    return flat[:top_k]


class MapSet:
    """Several ``Localizer``s (one per shard) sharing one config and one query camera."""

    def __init__(self, shards: list[Localizer], paths: list[Path], path: Path | None = None):
        if not shards or len(shards) != len(paths):
            raise ValueError("one Localizer per shard path is required")
        check_compatible([s.data.orb_config for s in shards], paths)
        if any(s.config != shards[0].config for s in shards):
            raise ValueError("the shards' Localizers must share one LocalizeConfig")
        names = [shard_name(p) for p in paths]
        if len(set(names)) != len(names):
            raise MapError("two shards have the same file name", where=path)
        self.path = path
        self.paths = paths
        self.shards = shards
        for s, name in zip(shards, names, strict=True):
            s.shard = name
        self.names = names
        counts = [s.data.n_frames for s in shards]
        self.frame_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self.camera = shards[0].camera
        self._data: MapData | None = None

    @property
    def config(self) -> LocalizeConfig:
        return self.shards[0].config

    @property
    def camera(self) -> Camera:
        return self._camera

    @camera.setter
    def camera(self, camera: Camera) -> None:
        """The query camera, the same for every shard (keypoints are undistorted once)."""
        self._camera = camera
        for s in self.shards:
            s.camera = camera

    @property
    def data(self) -> MapData:
        """A catalog of the whole set (``catalog``): frames, held-out frames and recordings
        of every shard (recording numbers over the set), the first shard's settings."""
        if self._data is None:
            first = self.shards[0].data
            recordings: list = []
            frames, heldout, counts = [], [], []
            for s in self.shards:
                shift = len(recordings)
                recordings += s.data.recordings
                counts.append(np.diff(s.data.feature_offsets))
                for src, dst in ((s.data.frames, frames), (s.data.heldout, heldout)):
                    dst.append(FrameTable(src.index, src.timestamp_s, src.rgb, src.depth,
                                          src.t_world_cam,
                                          np.asarray(src.recording, np.int32) + shift))
            self._data = catalog(dataclasses.replace(
                first, frames=FrameTable.concatenate(frames),
                heldout=FrameTable.concatenate(heldout), recordings=recordings, path=self.path,
                feature_offsets=np.concatenate([[0], np.cumsum(np.concatenate(counts))]
                                               ).astype(np.int64)))
        return self._data

    def owner(self, result: Localization) -> tuple[Localizer, int | None]:
        """The shard of a result's best view and the view's frame number in that shard."""
        if result.shard is None or result.best_frame is None:
            return self.shards[0], result.best_frame
        i = self.names.index(result.shard)
        return self.shards[i], int(result.best_frame - self.frame_offsets[i])

    def for_parallel_queries(self, jobs: int) -> MapSet:
        """As ``Localizer.for_parallel_queries``: the set itself (its shards share the
        config, and a query extracts once)."""
        return self

    def localize(self, query: QueryInput) -> Localization:
        watch = Stopwatch()
        first = self.shards[0]
        feats = first.extract(query.image)
        watch.lap("extract")
        per_shard: list[list[tuple[Localizer, Candidate]]] = []
        shard_ms: dict[str, float] = {}
        if len(feats) >= self.config.min_keypoints:
            for name, s in zip(self.names, self.shards, strict=True):
                t0 = time.perf_counter()
                per_shard.append([(s, c) for c in s.retrieve(feats)])
                shard_ms[name] = (time.perf_counter() - t0) * 1e3
        watch.lap("retrieve")
        res = first.conclude(query, feats, pool_candidates(per_shard, self.config.top_k),
                             watch)
        return self.to_set_frames(res, shard_ms)

    def to_set_frames(self, res: Localization, shard_ms: dict[str, float]) -> Localization:
        """A shard's answer with ``best_frame`` numbered over the set and the per-shard
        retrieval times in ``timings_ms["retrieve_shards"]``."""
        if res.shard is not None and res.best_frame is not None:
            res.best_frame += int(self.frame_offsets[self.names.index(res.shard)])
        res.timings_ms["retrieve_shards"] = shard_ms  # type: ignore[assignment]
        return res

    def info(self) -> dict[str, Any]:
        """A JSON-ready description of the set (``reloc info``, summary.json)."""
        return {"path": None if self.path is None else str(self.path.resolve()),
                "n_shards": len(self.shards), "n_frames": int(self.frame_offsets[-1]),
                "n_heldout": sum(len(s.data.heldout) for s in self.shards),
                "sequence_name": ", ".join(r.name for r in self.data.recordings),
                "index_kind": self.shards[0].data.index_kind or None,
                "orb_config": self.shards[0].data.orb_config.name,
                "shards": [{"name": n, **map_info(s.data)}
                           for n, s in zip(self.names, self.shards, strict=True)]}


def load_map_set(path: str | Path, config: LocalizeConfig | None = None,
                 camera: Camera | None = None) -> MapSet:
    """A ``MapSet`` of the map files of a folder or manifest (each read memory-mapped).
    camera: the query camera (default: the first shard's). Raises MapError."""
    path = Path(path)
    config = config or LocalizeConfig()
    paths = shard_paths(path)
    shards = [load_localizer(p, config, camera) for p in paths]
    return MapSet(shards, paths, path)


def load_map(path: str | Path, config: LocalizeConfig | None = None,
             camera: Camera | None = None) -> Localizer | MapSet:
    """A map file's ``Localizer``, or a map set's ``MapSet`` (``is_map_set``), opened in
    this process (``reloc.distributed.cluster.load_map`` opens them on Dask workers)."""
    if is_map_set(path):
        return load_map_set(path, config, camera)
    return load_localizer(path, config, camera)


def set_summary(path: str | Path) -> dict[str, Any]:
    """``reloc info`` of a map set: per shard ``mapdb.map_summary``, and the totals."""
    paths = shard_paths(path)
    datas = [read_map(p, load_index=True) for p in paths]
    check_compatible([d.orb_config for d in datas], paths)
    shards = [describe_map(d, p) for d, p in zip(datas, paths, strict=True)]
    return {"path": str(path), "n_shards": len(shards),
            "n_frames": sum(s["n_frames"] for s in shards),
            "n_heldout": sum(s["n_heldout"] for s in shards),
            "n_features": sum(s["n_features"] for s in shards),
            "size_bytes": sum(s["size_bytes"] for s in shards),
            "orb_config": shards[0]["orb_config"],
            "shards": [{"name": shard_name(p), **s} for p, s in zip(paths, shards,
                                                                    strict=True)]}
