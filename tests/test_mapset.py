"""Map sets (``reloc.localization.mapset``): a one-shard set answers as its map does, a set
answers each recording's queries from the right shard, shards with other ORB settings are
refused, and query / evaluate / info accept a set."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import assert_one_line_error, run_cli

from reloc.build.builder import build_map
from reloc.core.geometry import pose_errors
from reloc.evaluation.evaluator import evaluate
from reloc.features.orb import OrbConfig
from reloc.io.images import read_gray
from reloc.io.tum import load_sequence
from reloc.localization.localize import LocalizeConfig, QueryInput, load_localizer
from reloc.localization.mapset import MapSet, load_map_set, write_manifest
from reloc.mapfile.mapdb import read_map


def _without_set_fields(d: dict) -> dict:
    d = dict(d)
    d.pop("timings_ms")
    if d.get("best_frame"):
        d["best_frame"] = {k: v for k, v in d["best_frame"].items() if k != "shard"}
    return d


@pytest.fixture(scope="module")
def fr3_shard(fr3_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("shard3") / "fr3.h5"
    build_map(fr3_dir, out, holdout_every=5, jobs=2)
    return out


def test_one_shard_set_answers_as_its_map(fr1_map, fr1_dir, tmp_path):
    manifest = write_manifest(tmp_path / "one.mapset.json", [fr1_map])
    single = load_localizer(fr1_map)
    mapset = load_map_set(manifest)
    seq = load_sequence(fr1_dir)
    n_localized = 0
    for i in single.data.heldout.index[::6]:
        f = seq.frames[int(i)]
        q = QueryInput(read_gray(fr1_dir / f.rgb), name=f.rgb,
                       gt_t_world_cam=np.asarray(f.t_world_cam))
        a, b = single.localize(q), mapset.localize(q)
        assert _without_set_fields(a.to_dict()) == _without_set_fields(b.to_dict())
        assert set(b.timings_ms["retrieve_shards"]) == {"fr1"}
        if b.localized:
            n_localized += 1
            assert b.shard == "fr1" and b.to_dict()["best_frame"]["shard"] == "fr1"
            assert b.best_frame == a.best_frame
    assert n_localized >= 6


def test_two_shards_answer_from_the_right_shard(fr1_map, fr3_shard, fr1_dir, fr3_dir,
                                                tmp_path):
    mapset = load_map_set(write_manifest(tmp_path / "two.mapset.json", [fr1_map, fr3_shard]))
    n1 = read_map(fr1_map, load_index=False).n_frames
    assert mapset.data.n_frames == n1 + read_map(fr3_shard, load_index=False).n_frames
    for seq_dir, shard, cam in ((fr1_dir, "fr1", "fr1"), (fr3_dir, "fr3", "fr3")):
        from reloc.core.camera import PRESETS

        mapset.camera = PRESETS[cam]
        seq = load_sequence(seq_dir)
        held = [seq.frames[int(i)] for i in read_map(
            fr1_map if shard == "fr1" else fr3_shard, load_index=False).heldout.index[::10]]
        held = [f for f in held if f.t_world_cam is not None][:8]
        ok = 0
        for f in held:
            r = mapset.localize(QueryInput(read_gray(seq_dir / f.rgb)))
            if not r.localized:
                continue
            assert r.shard == shard
            owner, frame = mapset.owner(r)
            assert owner.shard == shard and r.best_frame == frame + (n1 if shard == "fr3" else 0)
            te, re = pose_errors(r.t_world_cam, np.asarray(f.t_world_cam))
            assert te < 0.05 and re < 5.0
            ok += 1
        assert ok >= len(held) - 1


def test_evaluate_and_info_accept_a_set(fr1_map, fr1_dir, tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    (folder / "fr1.h5").symlink_to(fr1_map)
    cfg = LocalizeConfig()
    a = evaluate(fr1_dir, fr1_map, config=cfg, every=8).summary
    b = evaluate(fr1_dir, folder, config=cfg, every=8).summary
    for k in ("n_queries", "n_localized", "trans_err_m", "rot_err_deg", "recall_at_1"):
        assert a[k] == b[k], k
    assert b["map"]["n_shards"] == 1 and b["map"]["shards"][0]["name"] == "fr1"
    res = run_cli("info", str(folder), "--json")
    assert res.exit_code == 0, res.output
    s = json.loads(res.stdout)
    assert s["n_shards"] == 1 and s["n_frames"] == read_map(fr1_map).n_frames
    res = run_cli("info", str(folder))
    assert res.exit_code == 0 and "1 shards" in res.stdout


def test_cli_query_on_a_set_names_the_shard(fr1_map, fr1_dir, tmp_path):
    manifest = write_manifest(tmp_path / "one.mapset.json", [fr1_map])
    img = fr1_dir / read_map(fr1_map).heldout.rgb[3]
    a = run_cli("query", str(img), "--map", str(fr1_map), "--json")
    b = run_cli("query", str(img), "--map", str(manifest), "--json")
    assert a.exit_code == b.exit_code == 0, b.output
    da, db = json.loads(a.stdout), json.loads(b.stdout)
    assert db["best_frame"]["shard"] == "fr1"
    assert _without_set_fields(da) == _without_set_fields(db)
    human = run_cli("query", str(img), "--map", str(manifest), "--draw",
                    str(tmp_path / "d.png"))
    assert human.exit_code == 0 and "shard fr1, map frame" in human.stdout
    assert (tmp_path / "d.png").is_file()


def test_incompatible_shards_are_refused(synth_dir, tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    build_map(synth_dir, a, holdout_every=5, jobs=1)
    build_map(synth_dir, b, holdout_every=5, jobs=1, orb=OrbConfig(n_features=500))
    res = run_cli("query", str(synth_dir / "rgb" / sorted((synth_dir / "rgb").iterdir())[0].name),
                  "--map", str(tmp_path))
    assert_one_line_error(res, "b.h5", "ORB settings")
    res = run_cli("info", str(tmp_path))
    assert_one_line_error(res, "b.h5", "ORB settings")
    with pytest.raises(ValueError):
        MapSet([], [])


def test_bad_manifests_are_one_line_errors(tmp_path):
    bad = tmp_path / "x.mapset.json"
    bad.write_text('{"maps": [1, 2]}')
    assert_one_line_error(run_cli("info", str(bad)), "x.mapset.json", "maps")
    bad.write_text('{"maps": \n[')
    assert_one_line_error(run_cli("info", str(bad)), "x.mapset.json:", "not JSON")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(run_cli("info", str(empty)), "no map files")


def test_evaluate_a_recording_in_the_second_shard(fr1_map, fr3_shard, fr3_dir, tmp_path):
    """fr3's held-out frames against the set (fr1, fr3): the queries and the camera of
    the shard holding fr3, answers as from fr3's map alone."""
    import reloc

    manifest = write_manifest(tmp_path / "two.mapset.json", [fr1_map, fr3_shard])
    alone = evaluate(fr3_dir, fr3_shard, every=2).summary
    both = evaluate(fr3_dir, manifest, every=2).summary
    assert both["query_camera"] == "fr3" and both["queries"]["source"] == "heldout"
    for k in ("n_queries", "n_localized", "trans_err_m", "rot_err_deg", "recall_at_1"):
        assert both[k] == alone[k], k
    assert alone["n_localized"] >= alone["n_queries"] - 1
    # the Python entry point takes a set's path too
    seq = load_sequence(fr3_dir)
    f = next(f for f in seq.frames if f.index % 5 == 0 and f.t_world_cam is not None)
    from reloc.core.camera import PRESETS

    r = reloc.localize_image(fr3_dir / f.rgb, reloc.load_map(manifest, camera=PRESETS["fr3"]))
    assert r.localized and r.shard == "fr3"
    te, _ = pose_errors(r.t_world_cam, np.asarray(f.t_world_cam))
    assert te < 0.05


def test_cli_shards_without_a_scheduler(synth_dir, tmp_path):
    other = tmp_path / "synthetic_two"
    from reloc.synth import synthesize_sequence

    synthesize_sequence(other, n_frames=12, seed=1)
    res = run_cli("build-map", str(synth_dir), str(other), "--shards", "-o",
                  str(tmp_path / "set"), "--holdout-every", "4", "--jobs", "1")
    assert res.exit_code == 0, res.output
    assert "map set" in res.stdout and "2 shards" in res.stdout
    for seq in (synth_dir, other):
        alone = build_map(seq, tmp_path / f"{seq.name}-alone.h5", holdout_every=4, jobs=1)
        a, b = read_map(alone.path), read_map(tmp_path / "set" / f"{seq.name}.h5")
        np.testing.assert_array_equal(a.features.descriptors, b.features.descriptors)
        np.testing.assert_array_equal(a.features.points_world, b.features.points_world)
    res = run_cli("build-map", str(synth_dir), "--shards", "-o", str(tmp_path / "set"))
    assert_one_line_error(res, "set", "exists")
