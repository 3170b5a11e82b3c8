"""Helpers of the tests: small sequence folders, broken files, CLI runs, and TUM files
read and ground truth interpolated without reloc (references for the pipeline's output).

A "mini sequence" is a few frames of a real TUM sequence *copied* (never linked:
tests overwrite files in it) into a temporary folder, with rgb.txt, depth.txt and
groundtruth.txt cut down to those frames.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from click.testing import CliRunner, Result

from reloc.cli.main import cli


@dataclass
class MiniSequence:
    root: Path
    rgb: list[str]  # relative paths, in rgb.txt order
    depth: list[str]

    def path(self, rel: str) -> Path:
        return self.root / rel


def _data_rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def make_mini_sequence(src: Path, dst: Path, n_frames: int = 4, start: int = 10,
                       stride: int = 1) -> MiniSequence:
    """Copy ``n_frames`` colour frames (from data row ``start``, every ``stride``-th) of
    ``src`` with their nearest depth frames and the ground truth around them to ``dst``."""
    rgb_rows = _data_rows(src / "rgb.txt")[start:start + n_frames * stride:stride]
    depth_all = _data_rows(src / "depth.txt")
    depth_ts = np.array([float(r.split()[0]) for r in depth_all])
    rgb_ts = [float(r.split()[0]) for r in rgb_rows]
    depth_rows = [depth_all[int(np.argmin(np.abs(depth_ts - t)))] for t in rgb_ts]
    gt_rows = [r for r in _data_rows(src / "groundtruth.txt")
               if rgb_ts[0] - 0.2 <= float(r.split()[0]) <= rgb_ts[-1] + 0.2]
    (dst / "rgb").mkdir(parents=True)
    (dst / "depth").mkdir()
    for row in rgb_rows + depth_rows:
        rel = row.split()[1]
        shutil.copyfile(src / rel, dst / rel)
    (dst / "rgb.txt").write_text("# color images\n# timestamp filename\n"
                                 + "\n".join(rgb_rows) + "\n")
    (dst / "depth.txt").write_text("# depth maps\n# timestamp filename\n"
                                   + "\n".join(depth_rows) + "\n")
    (dst / "groundtruth.txt").write_text("# timestamp tx ty tz qx qy qz qw\n"
                                         + "\n".join(gt_rows) + "\n")
    return MiniSequence(dst, [r.split()[1] for r in rgb_rows], [r.split()[1] for r in depth_rows])


def write_png(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_symlink():
        path.unlink()
    ok, buf = cv2.imencode(".png", image)
    assert ok
    path.write_bytes(buf.tobytes())
    return path


# ---------------------------------------------------------------- references
# Reading TUM files and interpolating ground truth written out here, sharing no code
# with reloc, for tests that check the pipeline against an independent reference.


def tum_rows(path: Path) -> list[list[str]]:
    """The data rows of a TUM text file (rgb.txt, depth.txt, groundtruth.txt), split."""
    return [ln.split() for ln in path.read_text().splitlines()
            if ln.strip() and not ln.startswith("#")]


def nearest_depth_file(seq_dir: Path, t: float) -> str:
    """The depth image of depth.txt whose timestamp is nearest to ``t``."""
    rows = tum_rows(seq_dir / "depth.txt")
    return min(rows, key=lambda r: abs(float(r[0]) - t))[1]


def gt_pose_at(gt: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """R_world_cam (3, 3), t_world_cam (3,) at time ``t`` from groundtruth.txt rows
    (N, 8): linear translation and quaternion slerp between the bracketing samples."""
    from scipy.spatial.transform import Rotation

    i = int(np.searchsorted(gt[:, 0], t, side="right")) - 1
    assert 0 <= i < len(gt) - 1 and gt[i + 1, 0] - gt[i, 0] < 0.1
    f = (t - gt[i, 0]) / (gt[i + 1, 0] - gt[i, 0])
    position = (1 - f) * gt[i, 1:4] + f * gt[i + 1, 1:4]
    q0 = gt[i, 4:8] / np.linalg.norm(gt[i, 4:8])
    q1 = gt[i + 1, 4:8] / np.linalg.norm(gt[i + 1, 4:8])
    if q0 @ q1 < 0:
        q1 = -q1
    angle = np.arccos(np.clip(q0 @ q1, -1.0, 1.0))
    if angle < 1e-12:
        q = q0
    else:
        q = (np.sin((1 - f) * angle) * q0 + np.sin(f * angle) * q1) / np.sin(angle)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix(), position


def run_cli(*args: str, input: str | bytes | None = None) -> Result:
    """Run ``reloc ARGS`` in-process; stdout and stderr kept apart."""
    try:
        runner = CliRunner(mix_stderr=False)  # click < 8.2
    except TypeError:
        runner = CliRunner()
    return runner.invoke(cli, [str(a) for a in args], input=input, catch_exceptions=True,
                         prog_name="reloc")


def stderr_of(result: Result) -> str:
    try:
        return result.stderr
    except ValueError:
        return result.output


def assert_error(result: Result, code: int, *fragments: str) -> str:
    """The run failed with ``code``, printed no traceback, and its stderr holds every
    fragment; for a RelocError (code 2, not a usage error) exactly one line."""
    err = stderr_of(result)
    out = result.stdout
    assert result.exit_code == code, (result.exit_code, out, err, result.exception)
    assert "Traceback" not in err and "Traceback" not in out, err
    # a crash inside the runner (not through the error boundary) shows up as an exception
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    for frag in fragments:
        assert frag in err, (frag, err)
    return err


def assert_one_line_error(result: Result, *fragments: str) -> str:
    err = assert_error(result, 2, *fragments)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("reloc: error: "), err
    return lines[0]


def assert_usage_error(result: Result, *fragments: str) -> str:
    err = assert_error(result, 2, *fragments)
    assert "Usage:" in err, err
    return err


def same_answer(a: Any, b: Any, rel: float = 1e-9) -> bool:
    """Whether two JSON answers are the same: equal keys, strings, counts and statuses,
    floats equal to ``rel`` (the compiled refinement and its numpy twin, which a one-shot
    ``reloc query`` uses, agree to rounding, not bit for bit)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_answer(a[k], b[k], rel) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(same_answer(x, y, rel)
                                        for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=rel, abs_tol=1e-12) or (a != a and b != b)
    return a == b


def fake_map_data(n_frames: int = 3, per_frame: int = 5, seed: int = 0):
    """A small, valid ``MapData`` with random content (no real images behind it)."""
    from reloc.core.camera import PRESETS
    from reloc.features.orb import OrbConfig
    from reloc.mapfile.mapdb import Features, FrameTable, MapData

    rng = np.random.default_rng(seed)
    n = n_frames * per_frame
    feats = Features(
        keypoints=rng.uniform(0, 600, (n, 6)).astype(np.float32),
        keypoints_undist=rng.uniform(0, 600, (n, 2)).astype(np.float32),
        descriptors=rng.integers(0, 256, (n, 32), dtype=np.uint8),
        depth_m=rng.uniform(0.5, 4, n).astype(np.float32),
        points_cam=rng.normal(size=(n, 3)).astype(np.float32),
        points_world=rng.normal(size=(n, 3)).astype(np.float32),
    )
    frames = FrameTable(
        index=np.arange(n_frames, dtype=np.int64),
        timestamp_s=1305031102.0 + np.arange(n_frames) * 0.1,
        rgb=[f"rgb/{i}.png" for i in range(n_frames)],
        depth=[f"depth/{i}.png" for i in range(n_frames)],
        t_world_cam=np.hstack([rng.normal(size=(n_frames, 3)),
                               np.tile([0, 0, 0, 1.0], (n_frames, 1))]),
    )
    return MapData(camera=PRESETS["fr1"], orb_config=OrbConfig(n_features=500), frames=frames,
                   feature_offsets=np.arange(0, n + 1, per_frame, dtype=np.int64),
                   features=feats, sequence_dir="/data/seq", sequence_name="seq")


@pytest.fixture(autouse=True, scope="module")
def faiss_single_thread():
    """faiss' OpenMP threads spin: on a busy 2-core machine a 2-thread IVF search or build is
    up to ~75x slower than a 1-thread one. These tests are about errors, not speed."""
    try:
        from reloc.retrieval.index import get_num_threads, set_num_threads
    except ImportError:
        yield
        return
    before = get_num_threads()
    set_num_threads(1)
    yield
    set_num_threads(before)


def as_format_version_1(src, dst) -> None:
    """The map ``src`` of format version 2 as reloc wrote format version 1 (no
    recordings; unsealed) at ``dst``."""
    import h5py

    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            if k != "recordings":
                b.attrs[k] = v
        b.attrs["format_version"] = 1
        for g in a:
            a.copy(g, b)
        for g in ("frames", "heldout"):
            del b[f"{g}/recording"]


def as_format_version_2(src, dst):
    """The map ``src`` (any version) written as format version 2 at ``dst``: an ivf
    index as the faiss blob that version stored."""
    from reloc.mapfile.mapdb import read_map, write_map
    from reloc.retrieval.index import load_map_index

    data = read_map(src)
    index = load_map_index(data)
    if data.index_arrays is not None:
        data.index_blob, data.index_arrays = index.serialize(), None
    return write_map(dst, data, format_version=2)
