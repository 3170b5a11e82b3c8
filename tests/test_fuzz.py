"""Property-based fuzzing of every reader of untrusted input.

Each reader either returns a well-formed result or raises a ``RelocError`` subclass
(FormatError / SequenceError / CameraError / ImageError / MapError) -- never any other
exception, and never hangs. Example counts are modest so the file runs in seconds.
"""

from __future__ import annotations

import functools
import io
import math
import os
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import fake_map_data
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from reloc.core.camera import Camera, parse_camera_yaml
from reloc.core.errors import (
    CameraError,
    FormatError,
    ImageError,
    MapError,
    RelocError,
    SequenceError,
)
from reloc.io.images import read_depth, read_gray
from reloc.io.tum import TIME_EPS_S, load_sequence, read_file_list, read_trajectory
from reloc.mapfile.mapdb import read_map, write_map

# RELOC_FUZZ_SCALE=20 for a deeper run; no example database in the repository
_SCALE = float(os.environ.get("RELOC_FUZZ_SCALE", "1"))
_COMMON = dict(deadline=None, database=None,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FAST = settings(max_examples=int(200 * _SCALE), **_COMMON)
SLOWER = settings(max_examples=int(120 * _SCALE), **_COMMON)


@pytest.fixture(scope="module")
def scratch():
    d = Path(tempfile.mkdtemp(prefix="reloc-fuzz-"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


# --------------------------------------------------------------------------- strategies

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**20, 10**20).map(str),
    st.sampled_from(["0", "1", "-0.0", "1e308", "1e-320", "1e999", "nan", "inf", "-Infinity",
                     "0x10", "1_000", "1.", ".5", "+3", "١٢", "1e", "--1", "1,5"]),
)
TOKENS = st.one_of(NUMBERS, st.sampled_from(["rgb/1.png", "depth/a.png", "#", "#x", "a b",
                                             "\x00", "\u00e9", "\ufeff", "\u2028"]),
                   st.text(max_size=8))
SEPARATORS = st.sampled_from([" ", "\t", "  ", " \t", "\x0b", "\x0c", "\u3000"])
BREAKS = st.sampled_from(["\n", "\r\n", "\r"])


@st.composite
def tum_text(draw, n_cols: int) -> str:
    """Mostly rows of about ``n_cols`` numeric-looking tokens, sometimes anything."""
    rows = []
    for _ in range(draw(st.integers(0, 12))):
        kind = draw(st.integers(0, 9))
        if kind == 0:
            rows.append(draw(st.text(max_size=40)))
        elif kind == 1:
            rows.append("#" + draw(st.text(max_size=20)))
        else:
            n = draw(st.sampled_from([n_cols] * 6 + [n_cols - 1, n_cols + 1, 0, 1]))
            toks = draw(st.lists(TOKENS, min_size=n, max_size=n))
            rows.append(draw(SEPARATORS).join(toks))
    return "".join(r + draw(BREAKS) for r in rows)


@st.composite
def trajectory_text(draw) -> str:
    """Rows that are valid more often than not: increasing stamps, near-unit quaternions."""
    t = draw(st.floats(0, 1e9))
    rows = []
    for _ in range(draw(st.integers(0, 8))):
        t += draw(st.floats(-0.01, 0.1))
        q = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
        if draw(st.booleans()) and np.linalg.norm(q) > 1e-3:
            q = q / np.linalg.norm(q) * draw(st.floats(0.98, 1.02))
        p = draw(st.lists(st.floats(-1e3, 1e3), min_size=3, max_size=3))
        rows.append(" ".join(repr(float(v)) for v in [t, *p, *q]))
    return "\n".join(rows)


# ----------------------------------------------------------------------------- TUM text


def _check_file_list(result):
    stamps, names = result
    assert stamps.dtype == np.float64 and len(stamps) == len(names)
    assert np.isfinite(stamps).all() and np.all(np.diff(stamps) > 0)
    assert all(name and not any(c.isspace() for c in name) for name in names)


def _check_trajectory(traj):
    n = len(traj)
    assert traj.positions_xyz.shape == (n, 3) and traj.quats_xyzw.shape == (n, 4)
    assert np.isfinite(traj.poses_tum).all()
    assert np.all(np.diff(traj.timestamps_s) > 0)
    np.testing.assert_allclose(np.linalg.norm(traj.quats_xyzw, axis=1), 1.0, atol=1e-9)


@FAST
@given(st.one_of(st.text(), tum_text(2)))
def test_read_file_list_text(text):
    try:
        result = read_file_list(io.StringIO(text))
    except FormatError:
        return
    _check_file_list(result)


@FAST
@given(st.one_of(st.text(), tum_text(8), trajectory_text()))
def test_read_trajectory_text(text):
    try:
        traj = read_trajectory(io.StringIO(text))
    except FormatError:
        return
    _check_trajectory(traj)


@FAST
@given(st.one_of(st.binary(max_size=300), tum_text(2).map(lambda s: s.encode("utf-8")),
                 st.text().map(lambda s: s.encode("utf-16"))))
def test_read_lists_from_arbitrary_bytes(scratch, data):
    p = scratch / "list.txt"
    p.write_bytes(data)
    for reader, check in ((read_file_list, _check_file_list),
                          (read_trajectory, _check_trajectory)):
        try:
            result = reader(p)
        except (FormatError, SequenceError):
            continue
        check(result)


@st.composite
def sequence_files(draw) -> dict[str, str]:
    """rgb.txt, depth.txt and groundtruth.txt that fit together some of the time."""
    t0 = draw(st.floats(1e5, 2e9))
    n = draw(st.integers(0, 5))
    rgb = [t0 + i / 30 + draw(st.floats(-0.01, 0.01)) for i in range(n)]
    depth = [t + draw(st.floats(-0.05, 0.05)) for t in rgb]
    gt_stamps = sorted({t0 + draw(st.floats(-0.2, 0.4)) for _ in range(draw(st.integers(0, 8)))})
    files = {
        "rgb.txt": "".join(f"{t!r} rgb/{i}.png\n" for i, t in enumerate(rgb)),
        "depth.txt": "".join(f"{t!r} depth/{i}.png\n" for i, t in enumerate(depth)),
        "groundtruth.txt": "".join(f"{t!r} 1 2 3 0 0 0 1\n" for t in gt_stamps),
    }
    # now and then, break one of them
    victim = draw(st.sampled_from([None, None, "rgb.txt", "depth.txt", "groundtruth.txt"]))
    if victim is not None:
        files[victim] = draw(st.one_of(st.text(max_size=60), tum_text(2), tum_text(8)))
    return files


@SLOWER
@given(sequence_files(), st.booleans(), st.sampled_from([0.02, 0.001, 0.5]))
def test_load_sequence(scratch, files, make_images, max_dt):
    root = scratch / "seq"
    shutil.rmtree(root, ignore_errors=True)
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for name, text in files.items():
        (root / name).write_text(text, encoding="utf-8")
    if make_images:
        for i in range(5):
            (root / "rgb" / f"{i}.png").write_bytes(b"x")
            (root / "depth" / f"{i}.png").write_bytes(b"x")
    try:
        seq = load_sequence(root, max_dt_s=max_dt, check_files=make_images)
    except (FormatError, SequenceError):
        return
    assert seq.frames and [f.index for f in seq.frames] == list(range(len(seq.frames)))
    assert any(f.t_world_cam is not None for f in seq.frames)
    for f in seq.frames:
        if f.t_world_cam is not None:
            assert np.isfinite(f.t_world_cam).all()
            assert abs(np.linalg.norm(f.t_world_cam[3:]) - 1) < 1e-9
        if f.depth is not None:
            assert abs(f.depth_timestamp_s - f.timestamp_s) <= max_dt + TIME_EPS_S


# --------------------------------------------------------------------------- camera YAML

YAML_KEYS = ["Camera.fx", "Camera.fy", "Camera.cx", "Camera.cy", "Camera.k1", "Camera.k2",
             "Camera.p1", "Camera.p2", "Camera.k3", "Camera.width", "Camera.height",
             "DepthMapFactor", "Camera.fps", "Camera.bf"]


@st.composite
def camera_yaml(draw) -> str:
    lines = [draw(st.sampled_from(["%YAML:1.0", "---", "", "# comment"]))]
    for key in draw(st.lists(st.sampled_from(YAML_KEYS), max_size=14)):
        value = draw(st.one_of(NUMBERS, st.floats(0.1, 2000).map(repr), st.text(max_size=6)))
        quote = draw(st.sampled_from(["", '"', "'"]))
        lines.append(f"{key}{draw(st.sampled_from([':', ': ', ' : ']))}{quote}{value}{quote}"
                     + draw(st.sampled_from(["", "  # note"])))
    return "\n".join(lines)


@FAST
@given(st.one_of(st.text(), camera_yaml()))
def test_parse_camera_yaml(text):
    try:
        cam = parse_camera_yaml(text, source="cam.yaml")
    except (FormatError, CameraError):
        return
    assert isinstance(cam, Camera)
    values = [cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist, cam.depth_scale]
    assert all(math.isfinite(v) for v in values)
    assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0


# --------------------------------------------------------------------------------- images


def _small_images() -> list[bytes]:
    rng = np.random.default_rng(0)
    return [
        cv2.imencode(".png", rng.integers(0, 256, (12, 16), dtype=np.uint8))[1].tobytes(),
        cv2.imencode(".png", rng.integers(0, 65536, (12, 16), dtype=np.uint16))[1].tobytes(),
        cv2.imencode(".png", rng.integers(0, 256, (12, 16, 4), dtype=np.uint8))[1].tobytes(),
        cv2.imencode(".jpg", rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))[1].tobytes(),
        cv2.imencode(".bmp", rng.integers(0, 256, (12, 16, 3), dtype=np.uint8))[1].tobytes(),
    ]


IMAGES = _small_images()


@st.composite
def mutated(draw, originals: list[bytes]) -> bytes:
    data = bytearray(draw(st.sampled_from(originals)))
    for _ in range(draw(st.integers(0, 6))):
        data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    return bytes(data)


@FAST
@given(st.one_of(st.binary(max_size=400), mutated(IMAGES),
                 st.binary(max_size=64).map(lambda b: b"\x89PNG\r\n\x1a\n" + b)))
def test_image_readers(scratch, data):
    p = scratch / "img.png"
    p.write_bytes(data)
    for reader in (read_gray, read_depth):
        for size in (None, (16, 12)):
            try:
                img = reader(p, expected_size=size)
            except ImageError:
                continue
            assert isinstance(img, np.ndarray) and img.ndim == 2
            assert img.dtype == (np.uint8 if reader is read_gray else np.uint16)
            if size is not None:
                assert img.shape == (12, 16)


def test_png_header_claiming_a_huge_image_is_rejected_before_decoding(scratch):
    data = bytearray(IMAGES[0])
    data[16:24] = (200000).to_bytes(4, "big") + (200000).to_bytes(4, "big")
    p = scratch / "bomb.png"
    p.write_bytes(bytes(data))
    with pytest.raises(ImageError, match="too large"):
        read_gray(p)


# ----------------------------------------------------------------------------------- maps


@functools.lru_cache(maxsize=1)
def small_map() -> bytes:
    """A small valid (sealed) map file, as bytes."""
    with tempfile.TemporaryDirectory() as d:
        return write_map(Path(d) / "small.h5", fake_map_data()).read_bytes()


def _read_map_bytes(scratch: Path, data: bytes) -> None:
    p = scratch / "fuzz.h5"
    p.write_bytes(data)
    try:
        m = read_map(p)
    except MapError:
        return
    assert m.n_frames > 0
    m.validate()


@FAST
@given(st.one_of(st.binary(max_size=600),
                 st.binary(max_size=600).map(lambda b: b"\x89HDF\r\n\x1a\n" + b),
                 st.binary(max_size=600).map(lambda b: b"RELOC-MAP 1\n" + b)))
def test_read_map_arbitrary_bytes(scratch, data):
    _read_map_bytes(scratch, data)


@SLOWER
@given(data=st.data())
def test_read_map_truncated_or_damaged(scratch, data):
    original = small_map()
    blob = bytearray(original)
    if data.draw(st.booleans()):
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    else:
        for _ in range(data.draw(st.integers(1, 4))):
            blob[data.draw(st.integers(0, len(blob) - 1))] ^= data.draw(st.integers(1, 255))
    assume(bytes(blob) != original)
    p = scratch / "damaged.h5"
    p.write_bytes(bytes(blob))
    try:
        read_map(p)
    except MapError:
        return
    pytest.fail("a damaged map was read without error")


def test_every_reloc_error_is_a_reloc_error():
    for cls in (FormatError, SequenceError, CameraError, ImageError, MapError):
        assert issubclass(cls, RelocError)
