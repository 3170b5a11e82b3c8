"""Several recordings in one map: a recording per frame, a camera per recording, answers
naming the recording of the best view, appending a recording without re-extracting the
others, and maps of format version 1 (one implicit recording)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from helpers import as_format_version_1, assert_one_line_error, make_mini_sequence, run_cli

from reloc.build.builder import build_map
from reloc.core.camera import PRESETS
from reloc.evaluation.evaluator import evaluate
from reloc.mapfile.mapdb import read_map, write_map

FR1_NAME = "rgbd_dataset_freiburg1_xyz"
FR3_NAME = "rgbd_dataset_freiburg3_teddy"


@pytest.fixture(scope="module")
def two_map(fr1_dir, fr3_dir, tmp_path_factory):
    """fr1_xyz and fr3_teddy in one map, every 5th frame of each held out."""
    out = tmp_path_factory.mktemp("two") / "two.h5"
    rep = build_map([fr1_dir, fr3_dir], out, holdout_every=5, jobs=2)
    return out, rep


def test_two_recordings_answer_with_the_right_recording(two_map, fr1_dir, fr3_dir):
    path, rep = two_map
    data = read_map(path)
    assert [r.name for r in data.recordings] == [FR1_NAME, FR3_NAME]
    assert [r.camera.name for r in data.recordings] == ["fr1", "fr3"]
    n1, n3 = (int((data.frames.recording == r).sum()) for r in (0, 1))
    assert (n1, n3) == (rep.recordings[0]["n_mapped"], rep.recordings[1]["n_mapped"])
    assert (n1, n3) == (211, 75)  # as the one-recording maps of each (test_build)
    # the index spans both recordings: one row of descriptors per feature of every frame
    assert int(data.feature_offsets[-1]) == len(data.features.descriptors)
    counts = {}
    for seq_dir, name, every in ((fr1_dir, FR1_NAME, 3), (fr3_dir, FR3_NAME, 1)):
        res = evaluate(seq_dir, path, every=every)
        assert res.summary["queries"]["source"] == "heldout"
        assert res.summary["query_camera"] == ("fr1" if name == FR1_NAME else "fr3")
        loc = [q for q in res.queries if q.localized]
        right = [q for q in loc if q.result.to_dict()["best_frame"]["recording"] == name]
        within = [q for q in right if q.trans_err_m < 0.05 and q.rot_err_deg < 5]
        counts[name] = {"queries": len(res.queries), "localized": len(loc),
                        "right_recording": len(right), "cross_recording": len(loc) - len(right),
                        "within_5cm_5deg": len(within)}
    print("two-recording map:", json.dumps(counts))
    for name, c in counts.items():
        assert c["cross_recording"] == 0, (name, c)
        assert c["within_5cm_5deg"] >= 0.9 * c["queries"], (name, c)
    # every 3rd of fr1's 54 held-out frames; fr3's 20 held-out frames, one without ground truth
    assert counts[FR1_NAME]["queries"] == 18 and counts[FR3_NAME]["queries"] == 19
    info = run_cli("info", path)
    assert info.exit_code == 0
    assert f"recording 0    {FR1_NAME}" in info.output and "camera fr1" in info.output
    assert f"recording 1    {FR3_NAME}" in info.output and "camera fr3" in info.output


def test_query_json_names_the_recording(two_map, fr3_dir):
    path, _ = two_map
    data = read_map(path)
    held = np.flatnonzero(data.heldout.recording == 1)[3]
    image = fr3_dir / data.heldout.rgb[held]
    res = run_cli("query", image, "--map", path, "--camera", "fr3", "--json")
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["status"] == "localized"
    assert out["best_frame"]["recording"] == FR3_NAME


@pytest.fixture(scope="module")
def minis(fr1_dir, fr3_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("minis")
    a = make_mini_sequence(fr3_dir, root / "rgbd_dataset_freiburg3_a", n_frames=6, start=20)
    b = make_mini_sequence(fr1_dir, root / "rgbd_dataset_freiburg1_b", n_frames=6, start=40)
    return a.root, b.root


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_append_equals_building_both_at_once(minis, tmp_path):
    a, b = minis
    joint = tmp_path / "joint.h5"
    build_map([a, b], joint, holdout_every=3, jobs=1, index="flat")
    appended = tmp_path / "appended.h5"
    build_map(a, appended, holdout_every=3, jobs=1, index="flat")
    before = read_map(appended, load_index=False, mmap=False)
    res = run_cli("build-map", b, "--append-to", appended, "--holdout-every", "3", "--jobs", "1",
                  "--index", "flat")
    assert res.exit_code == 0, res.output
    assert "(1 recordings kept)" in res.output
    j, x = read_map(joint), read_map(appended)
    assert [r.name for r in x.recordings] == [r.name for r in j.recordings]
    assert [r.camera for r in x.recordings] == [PRESETS["fr3"], PRESETS["fr1"]]
    np.testing.assert_array_equal(x.frames.recording, j.frames.recording)
    np.testing.assert_array_equal(x.heldout.recording, j.heldout.recording)
    np.testing.assert_array_equal(x.frames.t_world_cam, j.frames.t_world_cam)
    np.testing.assert_array_equal(x.feature_offsets, j.feature_offsets)
    for name in ("descriptors", "keypoints", "points_world"):
        np.testing.assert_array_equal(getattr(x.features, name), getattr(j.features, name))
    # the first recording's rows are the ones stored before, untouched
    n_old = len(before.features.descriptors)
    np.testing.assert_array_equal(x.features.descriptors[:n_old], before.features.descriptors)
    assert x.index_kind == j.index_kind == "flat"
    np.testing.assert_array_equal(x.index_blob, j.index_blob)


def test_append_refuses_other_orb_settings_and_a_recording_twice(minis, tmp_path):
    a, b = minis
    path = tmp_path / "m.h5"
    build_map(a, path, jobs=1, index="none")
    digest = _digest(path)
    res = run_cli("build-map", b, "--append-to", path, "--features", "500", "--jobs", "1")
    assert_one_line_error(res, str(path), "ORB settings", "differ from the map's")
    res = run_cli("build-map", a, "--append-to", path, "--jobs", "1")
    assert_one_line_error(res, str(path), "is already in the map")
    assert _digest(path) == digest
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.h5"]


def test_version_1_map_loads_as_one_recording(minis, tmp_path):
    a, _ = minis
    new = tmp_path / "v3.h5"
    build_map(a, new, holdout_every=2, jobs=1, index="none")
    v2 = write_map(tmp_path / "v2.h5", read_map(new), format_version=2)
    old = tmp_path / "v1.h5"
    as_format_version_1(v2, old)
    data = read_map(old)
    assert data.format_version == 1
    assert len(data.recordings) == 1
    rec = data.recordings[0]
    assert rec.name == "rgbd_dataset_freiburg3_a" and rec.camera == PRESETS["fr3"]
    assert rec.poses == {"kind": "groundtruth"}
    np.testing.assert_array_equal(data.frames.recording, np.zeros(data.n_frames))
    np.testing.assert_array_equal(data.heldout.recording, np.zeros(len(data.heldout)))
    res = evaluate(a, old)
    assert res.summary["n_queries"] == 3 and res.summary["n_localized"] == 3
    # a version-1 map can be appended to; the result is the current version
    out = tmp_path / "grown.h5"
    build_map(minis[1], out, append_to=old, jobs=1, index="none")
    grown = read_map(out)
    assert grown.format_version == 3 and [r.name for r in grown.recordings] == [
        "rgbd_dataset_freiburg3_a", "rgbd_dataset_freiburg1_b"]
