"""Other dataset layouts (reloc.io.layouts): 7-Scenes, ScanNet, ICL-NUIM in TUM layout.

Synthetic folders (``reloc synth --layout``) of one scene (seed 0): unit tests of the
readers and of the depth registration, then map -> evaluate end to end against the
ground truth, with the planted mistakes (wrong depth scale, inverted pose convention)
that the same floors must catch.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_one_line_error, run_cli

from reloc.core.camera import PRESETS, Camera, DepthCamera, parse_camera_yaml
from reloc.core.errors import FormatError, SequenceError
from reloc.core.geometry import matrix_to_pose_tum, pose_tum_to_matrix
from reloc.io.layouts import (
    INVALID_POSE,
    detect_layout,
    open_recording,
    read_pose_4x4,
)
from reloc.synth import make_scene
from reloc.synth.layouts import SCANNET_COLOR, SCANNET_DEPTH, synthesize_layout

N_7SCENES = 48  # 36 train (seq-01, seq-02), 12 test (seq-03)
N_SCANNET = 30

SCANNET_YAML = """%YAML:1.0
Camera.fx: {}
Camera.fy: {}
Camera.cx: {}
Camera.cy: {}
Camera.width: {}
Camera.height: {}
DepthMapFactor: 1000.0
Depth.fx: {}
Depth.fy: {}
Depth.cx: {}
Depth.cy: {}
Depth.width: {}
Depth.height: {}
""".format(*SCANNET_COLOR, *SCANNET_DEPTH)


@pytest.fixture(scope="session")
def seven_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("layouts") / "synthetic_7scenes"
    synthesize_layout(out, "7scenes", N_7SCENES, seed=0)
    return out


@pytest.fixture(scope="session")
def seven_map(tmp_path_factory, seven_dir) -> Path:
    out = tmp_path_factory.mktemp("layouts") / "seven.h5"
    r = run_cli("-q", "build-map", seven_dir, "-o", out, "--jobs", "2")
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture(scope="session")
def scannet_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("layouts") / "synthetic_scannet"
    synthesize_layout(out, "scannet", N_SCANNET, seed=0)
    return out


def _evaluate(seq: Path, map_path: Path, tmp: Path, *extra) -> dict:
    r = run_cli("-q", "evaluate", seq, "--map", map_path, "-o", tmp / "report", "--no-plots",
                "--json", "--overwrite", *extra)
    assert r.exit_code == 0, (r.output, r.exception)
    return json.loads(r.stdout)


# ---------------------------------------------------------------------- readers


def test_detect_layout(seven_dir, scannet_dir, tmp_path):
    assert detect_layout(seven_dir) == "7scenes"
    assert detect_layout(seven_dir / "seq-02") == "7scenes"
    assert detect_layout(scannet_dir) == "scannet"
    assert detect_layout(tmp_path) == "tum"  # nothing known: the TUM reader says what is missing


def _write_pose(path: Path, T: np.ndarray, sep: str = "\t") -> Path:
    path.write_text("".join(sep.join(f"{v:.7e}" for v in row) + "\n" for row in T))
    return path


def test_read_pose_4x4(tmp_path):
    T = pose_tum_to_matrix(np.array([0.1, -0.2, 1.3, 0.1, 0.2, -0.3, 0.9]))
    got = read_pose_4x4(_write_pose(tmp_path / "a.pose.txt", T))
    np.testing.assert_allclose(pose_tum_to_matrix(got), T, atol=1e-7)
    np.testing.assert_allclose(got, matrix_to_pose_tum(T), atol=1e-7)
    (tmp_path / "inf.txt").write_text("-inf -inf -inf -inf\n" * 4)
    assert read_pose_4x4(tmp_path / "inf.txt") is None
    cases = {  # (matrix, the line the error must name, a fragment of the message)
        "scaled": (T @ np.diag([2.0, 2.0, 2.0, 1.0]), 1, "not orthonormal"),
        "transposed-last-row": (T.T, 4, "last row"),
        "reflection": (T @ np.diag([1.0, 1.0, -1.0, 1.0]), 1, "determinant"),
    }
    for name, (M, line, fragment) in cases.items():
        path = _write_pose(tmp_path / f"{name}.txt", M)
        with pytest.raises(FormatError, match=fragment) as exc:
            read_pose_4x4(path)
        assert exc.value.where == f"{path}:{line}", name
    (tmp_path / "short.txt").write_text("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(FormatError, match="expected 4 columns") as exc:
        read_pose_4x4(tmp_path / "short.txt")
    assert exc.value.where.endswith("short.txt:2")


def test_seven_scenes_reader(seven_dir):
    seq = open_recording(seven_dir)
    assert seq.layout == "7scenes" and seq.camera == PRESETS["7scenes"]
    assert len(seq.frames) == N_7SCENES
    assert [f.split for f in seq.frames].count("test") == N_7SCENES // 4
    assert all(f.rgb.startswith("seq-03/") == (f.split == "test") for f in seq.frames)
    # frame-000000.pose.txt of seq-01 is frame 0 of the path
    info_T = synthesize_layout.__globals__["_poses"](1, 0)[0]
    np.testing.assert_allclose(pose_tum_to_matrix(seq.frames[0].t_world_cam), info_T, atol=1e-6)
    # one seq-XX folder alone: the same frames with the same timestamps
    alone = open_recording(seven_dir / "seq-03")
    test = [f for f in seq.frames if f.split == "test"]
    assert [f.timestamp_s for f in alone.frames] == [f.timestamp_s for f in test]
    assert alone.frames[0].rgb == "frame-000000.color.png" and alone.frames[0].split is None


def test_split_errors(seven_dir, tmp_path):
    scene = tmp_path / "scene"
    shutil.copytree(seven_dir, scene)
    (scene / "TestSplit.txt").write_text("sequence3\nsequence7\n")
    with pytest.raises(SequenceError, match="seq-07, which is missing") as exc:
        open_recording(scene)
    assert exc.value.where == f"{scene / 'TestSplit.txt'}:2"
    out = tmp_path / "m.h5"
    r = run_cli("build-map", scene, "-o", out)
    assert_one_line_error(r, "TestSplit.txt:2", "seq-07")
    assert not out.exists()
    (scene / "TestSplit.txt").write_text("sequence3\n")
    bad = scene / "seq-02" / "frame-000004.pose.txt"
    T = np.loadtxt(bad)
    _write_pose(bad, T @ np.diag([1.0, 1.0, 1.05, 1.0]))
    r = run_cli("build-map", scene, "-o", out)
    assert_one_line_error(r, f"{bad}:1", "not a rigid camera-to-world pose")
    assert not out.exists()
    r = run_cli("build-map", scene, "-o", out, "--poses", scene / "TrainSplit.txt")
    assert_one_line_error(r, f"{scene / 'TrainSplit.txt'}:1: not a pose row (1 columns)")


def test_scannet_reader(scannet_dir):
    seq = open_recording(scannet_dir)
    n_lost = len([i for i in range(N_SCANNET) if i % 9 == 4])
    assert seq.dropped[INVALID_POSE] == n_lost == 3
    assert [f.index for f in seq.frames if f.t_world_cam is None] == [4, 13, 22]
    cam = seq.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height) == SCANNET_COLOR
    d = cam.depth_camera
    assert (d.fx, d.fy, d.cx, d.cy, d.width, d.height) == SCANNET_DEPTH
    assert cam.depth_scale == 1000.0
    assert dataclasses.replace(parse_camera_yaml(SCANNET_YAML), name=cam.name) == cam


# ------------------------------------------------------------------ registration


def _exact_and_registered(cam: Camera, seed_time: float = 1.7):
    """Depth rendered from the colour camera (exact) and the depth camera's depth image
    registered into it."""
    from reloc.synth.layouts import _depth_units, _poses, _render

    scene = make_scene(0)
    T = _poses(int(seed_time / 0.2) + 1, 0)[-1]
    d = cam.depth_camera
    _, exact_m = _render(scene, T, (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height))
    _, depth_m = _render(scene, T @ d.T_color_depth_4x4, (d.fx, d.fy, d.cx, d.cy, d.width,
                                                          d.height))
    raw = _depth_units(depth_m, cam.depth_invalid)
    return exact_m, cam.register_depth(raw).astype(np.float64) / cam.depth_scale, raw


@pytest.mark.parametrize("which", ["7scenes", "scannet"])
def test_register_depth_matches_rendered(which):
    if which == "7scenes":
        cam = PRESETS["7scenes"]
    else:
        fx, fy, cx, cy, w, h = SCANNET_COLOR
        cam = Camera(fx, fy, cx, cy, width=w, height=h, depth_scale=1000.0,
                     depth_camera=DepthCamera(*SCANNET_DEPTH))
    exact_m, reg_m, raw = _exact_and_registered(cam)
    assert reg_m.shape == (cam.height, cam.width)
    both = (exact_m > 0) & (reg_m > 0)
    # 7-Scenes: the depth camera (f 585) sees ~(525/585)^2 = 80 % of the colour image
    coverage = both.sum() / (exact_m > 0).sum()
    assert coverage > (0.77 if which == "7scenes" else 0.95), coverage
    err = np.abs(reg_m[both] - exact_m[both])
    # ScanNet: each depth pixel covers ~2x2 colour pixels; on slanted surfaces its
    # neighbours' depth differs by more than 1 cm
    within_1cm = np.mean(err < 0.01)
    assert np.median(err) < 0.002, np.median(err)
    assert within_1cm > (0.97 if which == "7scenes" else 0.9), within_1cm
    if which == "7scenes":
        assert (raw == 65535).any() or (raw > 0).all()
        # read as if registered (no depth camera): clearly worse than registering
        plain = np.where(raw == 65535, 0, raw).astype(np.float64) / 1000.0
        ok = (exact_m > 0) & (plain > 0)
        assert np.mean(np.abs(plain[ok] - exact_m[ok]) < 0.01) < 0.5


def test_camera_file_depth_keys_round_trip():
    text = SCANNET_YAML + ("Depth.invalid: 65535\nDepth.T_color_depth: !!opencv-matrix\n"
                           "  rows: 4\n  cols: 4\n  dt: d\n"
                           "  data: [1, 0, 0, 0.025, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]\n")
    cam = parse_camera_yaml(text, "cam.yaml")
    assert cam.depth_invalid == 65535 and cam.depth_camera.T_color_depth[3] == 0.025
    assert Camera.from_dict(json.loads(json.dumps(cam.to_dict()))) == cam
    with pytest.raises(FormatError, match="missing Depth.cy"):
        parse_camera_yaml(SCANNET_YAML.replace("Depth.cy", "Depth.cz"), "cam.yaml")
    bad = text.replace("data: [1, 0, 0, 0.025", "data: [2, 0, 0, 0.025")
    with pytest.raises(FormatError, match="not orthonormal"):
        parse_camera_yaml(bad, "cam.yaml")


# ------------------------------------------------------------------- end to end


def test_seven_scenes_end_to_end(seven_dir, seven_map, tmp_path, capsys):
    """build-map SCENE maps the train split, evaluate SCENE queries the test split."""
    from reloc.mapfile.mapdb import read_map

    data = read_map(seven_map, load_index=False)
    assert data.n_frames == N_7SCENES - N_7SCENES // 4
    assert all(r.startswith(("seq-01/", "seq-02/")) for r in data.frames.rgb)
    assert len(data.heldout) == N_7SCENES // 4
    assert data.recordings[0].camera == PRESETS["7scenes"]  # stored with its depth camera
    s = _evaluate(seven_dir, seven_map, tmp_path)
    assert s["queries"]["source"] == "heldout" and s["n_queries"] == N_7SCENES // 4
    te = s["trans_err_m"]
    with capsys.disabled():
        print(f"\nsynthetic 7-Scenes: {s['n_localized']}/{s['n_queries']} localized, "
              f"within 2cm/2deg {s['within']['2cm_2deg']:.1%}, 5cm/5deg "
              f"{s['within']['5cm_5deg']:.1%}, median {te['median'] * 100:.2f} cm / "
              f"{s['rot_err_deg']['median']:.2f} deg, max {te['max'] * 100:.2f} cm")
    assert s["within"]["5cm_5deg"] >= 0.9 and s["within"]["2cm_2deg"] >= 0.9
    assert te["median"] < 0.005 and s["rot_err_deg"]["median"] < 0.5
    # the test sequence folder alone: its frames are not in the map, the same queries
    alone = _evaluate(seven_dir / "seq-03", seven_map, tmp_path)
    assert alone["queries"]["source"] == "sequence" and alone["n_queries"] == s["n_queries"]
    assert alone["trans_err_m"]["median"] == pytest.approx(te["median"], abs=1e-4)


def test_seven_scenes_planted_mistakes(seven_dir, tmp_path):
    """A wrong depth scale and world-to-camera poses: build-map refuses the map naming
    the cause (the pose check); forced, the floors above fail for it."""
    yaml = tmp_path / "mm_as_tum.yaml"
    yaml.write_text("Camera.fx: 525.0\nCamera.fy: 525.0\nCamera.cx: 320.0\nCamera.cy: 240.0\n"
                    "DepthMapFactor: 5000.0\nDepth.invalid: 65535\nDepth.fx: 585.0\n"
                    "Depth.fy: 585.0\nDepth.cx: 320.0\nDepth.cy: 240.0\n")
    scale = ["-q", "build-map", seven_dir, "-o", tmp_path / "scale.h5", "--camera", yaml,
             "--jobs", "2"]
    assert_one_line_error(run_cli(*scale), "depth units", "5x too small",
                          "depth scale 1000, not 5000")
    assert run_cli(*scale, "--ignore-pose-check").exit_code == 0
    s = _evaluate(seven_dir, tmp_path / "scale.h5", tmp_path)
    assert s["within"]["2cm_2deg"] < 0.5
    inverted = tmp_path / "inverted"
    shutil.copytree(seven_dir, inverted)
    for pose in inverted.glob("seq-*/frame-*.pose.txt"):
        _write_pose(pose, np.linalg.inv(np.loadtxt(pose)))
    inv = ["-q", "build-map", inverted, "-o", tmp_path / "inv.h5", "--jobs", "2"]
    assert_one_line_error(run_cli(*inv), "poses inverted")
    assert run_cli(*inv, "--ignore-pose-check").exit_code == 0
    s = _evaluate(inverted, tmp_path / "inv.h5", tmp_path)
    assert (s["within"]["5cm_5deg"] or 0.0) < 0.2


def test_scannet_end_to_end(scannet_dir, tmp_path, capsys):
    out = tmp_path / "scannet.h5"
    r = run_cli("build-map", scannet_dir, "-o", out, "--holdout-every", "3", "--jobs", "2")
    assert r.exit_code == 0, r.output
    # frames 4, 13, 22 have -inf poses; none is held out (index % 3 == 0), so all three
    # are mapped-role frames, skipped and counted
    assert "3 with a pose of -inf/NaN" in r.stdout
    s = _evaluate(scannet_dir, out, tmp_path)
    assert s["n_queries"] == 10  # 0, 3, ..., 27: all with a pose
    with capsys.disabled():
        print(f"\nsynthetic ScanNet: {s['n_localized']}/{s['n_queries']} localized, "
              f"within 5cm/5deg {s['within']['5cm_5deg']:.1%}, median "
              f"{s['trans_err_m']['median'] * 100:.2f} cm / {s['rot_err_deg']['median']:.2f} deg")
    assert s["within"]["5cm_5deg"] >= 0.9 and s["trans_err_m"]["median"] < 0.01


def test_query_camera_across_layouts(seven_map, scannet_dir, tmp_path):
    """A ScanNet folder (another camera and image size) against the 7-Scenes map of the
    same scene: the folder's own camera by default, or --camera; a wrong one is exit 2."""
    s = _evaluate(scannet_dir, seven_map, tmp_path)
    assert s["query_camera"].endswith("-intrinsics") and s["queries"]["source"] == "sequence"
    assert s["n_queries"] == N_SCANNET - 3
    assert s["within"]["5cm_5deg"] >= 0.8, s["within"]
    yaml = tmp_path / "scannet.yaml"
    yaml.write_text(SCANNET_YAML)
    s2 = _evaluate(scannet_dir, seven_map, tmp_path, "--camera", yaml, "--limit", "6")
    assert s2["query_camera"] == "scannet" and s2["n_queries"] == 6
    assert s2["within"]["5cm_5deg"] >= 0.8
    r = run_cli("evaluate", scannet_dir, "--map", seven_map, "-o", tmp_path / "r3",
                "--camera", "7scenes", "--no-plots")
    assert_one_line_error(r, "color/0.jpg", "648x484", "expects 640x480")


# ----------------------------------------------------------------- ICL-NUIM (TUM)


def test_icl_nuim_tum_layout(tmp_path):
    """ICL-NUIM's TUM-format release: integer frame numbers as timestamps and file names,
    depth 5000 per metre, groundtruth.txt at the frame times; it reads as TUM today."""
    from reloc.io.tum import read_file_list, write_trajectory
    from reloc.synth import synthesize_sequence

    src = tmp_path / "src"
    info = synthesize_sequence(src, n_frames=15, seed=0)
    icl = tmp_path / "living_room_traj0_frei_png"
    (icl / "rgb").mkdir(parents=True)
    (icl / "depth").mkdir()
    rows_rgb, rows_depth = [], []
    for i, (c, d) in enumerate(zip(info.rgb_paths, info.depth_paths, strict=True)):
        shutil.copyfile(c, icl / "rgb" / f"{i}.png")
        shutil.copyfile(d, icl / "depth" / f"{i}.png")
        rows_rgb.append(f"{i} rgb/{i}.png")
        rows_depth.append(f"{i} depth/{i}.png")
    (icl / "rgb.txt").write_text("\n".join(rows_rgb) + "\n")
    (icl / "depth.txt").write_text("\n".join(rows_depth) + "\n")
    poses = np.array([matrix_to_pose_tum(T) for T in info.T_world_cam])
    write_trajectory(icl / "groundtruth.txt", np.arange(15.0), poses[:, :3], poses[:, 3:])
    shutil.copyfile(src / "camera.yaml", icl / "camera.yaml")
    assert detect_layout(icl) == "tum" and read_file_list(icl / "rgb.txt")[0][3] == 3.0
    seq = open_recording(icl)
    assert all(f.depth == f"depth/{f.index}.png" for f in seq.frames)
    out = tmp_path / "icl.h5"
    assert run_cli("-q", "build-map", icl, "-o", out, "--holdout-every", "3",
                   "--jobs", "1").exit_code == 0
    s = _evaluate(icl, out, tmp_path)
    assert s["n_queries"] == 5 and s["within"]["2cm_2deg"] >= 0.8, s["within"]
