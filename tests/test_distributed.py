"""Building and querying on a real ``dask.distributed.LocalCluster`` (2 worker processes,
one thread each; one cluster for the module): the maps and answers equal the local
path's, shards per recording, a worker killed mid-run, and the missing extra."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest
from helpers import assert_one_line_error, run_cli, same_answer

from reloc.build.builder import build_map, build_shards
from reloc.evaluation.evaluator import evaluate
from reloc.io.images import read_gray
from reloc.io.tum import load_sequence
from reloc.localization.localize import LocalizeConfig, QueryInput, load_localizer
from reloc.localization.mapset import load_map_set, write_manifest
from reloc.mapfile.mapdb import read_map

distributed = pytest.importorskip("distributed") if not os.environ.get("CI") else \
    __import__("distributed")  # the test extra installs it: never skipped in CI

FEATURE_ARRAYS = ("keypoints", "keypoints_undist", "descriptors", "depth_m", "points_cam",
                  "points_world")


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


def assert_same_map(a, b) -> None:
    ma, mb = read_map(a), read_map(b)
    np.testing.assert_array_equal(ma.feature_offsets, mb.feature_offsets)
    for name in FEATURE_ARRAYS:
        np.testing.assert_array_equal(getattr(ma.features, name), getattr(mb.features, name))
    np.testing.assert_array_equal(ma.frames.t_world_cam, mb.frames.t_world_cam)
    assert ma.frames.rgb == mb.frames.rgb and ma.heldout.rgb == mb.heldout.rgb
    assert ma.index_kind == mb.index_kind
    np.testing.assert_array_equal(ma.index_blob, mb.index_blob)


def _kill_a_worker_when_busy(client, after_s: float = 0.0) -> threading.Thread:
    """SIGKILL one worker process as soon as it is running a task (its nanny restarts it)."""
    pids = client.run(os.getpid)

    def kill():
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            busy = [w for w, tasks in client.processing().items() if tasks]
            if busy:
                time.sleep(after_s)
                os.kill(pids[busy[0]], signal.SIGKILL)
                t.killed = pids[busy[0]]
                return
            time.sleep(0.01)

    t = threading.Thread(target=kill, daemon=True)
    t.killed = None
    t.start()
    return t


def test_build_equals_the_local_build(client, synth_dir, tmp_path):
    local = build_map(synth_dir, tmp_path / "local.h5", holdout_every=5, jobs=1)
    shared = build_map(synth_dir, tmp_path / "shared.h5", holdout_every=5, scheduler=client)
    sent = build_map(synth_dir, tmp_path / "sent.h5", holdout_every=5, scheduler=client,
                     send_images=True)
    assert_same_map(local.path, shared.path)
    assert_same_map(local.path, sent.path)
    assert shared.n_mapped == local.n_mapped == 48
    peaks = shared.peak_rss_bytes
    assert len(peaks["workers"]) == 2 and min(peaks["workers"].values()) > 50e6
    assert peaks["client"] > 50e6


def test_cli_build_on_a_slice_of_real_data(client, fr1_dir, tmp_path):
    args = ["build-map", str(fr1_dir), "--range", "0:2", "--holdout-every", "5"]
    a = run_cli(*args, "-o", str(tmp_path / "a.h5"), "--jobs", "1", "-q")
    b = run_cli(*args, "-o", str(tmp_path / "b.h5"), "--scheduler", client.scheduler.address)
    assert a.exit_code == 0 and b.exit_code == 0, b.output
    assert "per worker" in b.stdout
    assert_same_map(tmp_path / "a.h5", tmp_path / "b.h5")
    os.environ["RELOC_SCHEDULER"] = client.scheduler.address
    try:
        c = run_cli(*args, "-o", str(tmp_path / "c.h5"), "--send-images", "-q")
    finally:
        del os.environ["RELOC_SCHEDULER"]
    assert c.exit_code == 0, c.output
    assert_same_map(tmp_path / "a.h5", tmp_path / "c.h5")


def test_shards_one_per_recording(client, synth_dir, fr3_dir, tmp_path):
    from helpers import make_mini_sequence

    mini = make_mini_sequence(fr3_dir, tmp_path / "freiburg3_mini", n_frames=12, start=30).root
    reports = build_shards([synth_dir, mini], tmp_path / "set", holdout_every=4,
                           scheduler=client)
    assert sorted(p.name for p in (tmp_path / "set").iterdir()) == ["freiburg3_mini.h5",
                                                                     "synthetic_room.h5"]
    assert [r.path.parent for r in reports] == [tmp_path / "set"] * 2
    for seq in (synth_dir, mini):
        alone = build_map(seq, tmp_path / f"{seq.name}.h5", holdout_every=4, jobs=1)
        assert_same_map(alone.path, tmp_path / "set" / f"{seq.name}.h5")
    assert load_map_set(tmp_path / "set").data.n_frames == sum(r.n_mapped for r in reports)
    # a failing recording leaves no folder behind
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "rgb.txt").write_text("# nothing\n")
    res = run_cli("build-map", str(synth_dir), str(bad), "--shards", "-o",
                  str(tmp_path / "set2"), "--scheduler", client.scheduler.address)
    assert res.exit_code == 2
    assert not (tmp_path / "set2").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".set2")]


def _answers(localizer, seq_dir, frames):
    out = []
    for f in frames:
        q = QueryInput(read_gray(seq_dir / f.rgb), name=f.rgb,
                       gt_t_world_cam=np.asarray(f.t_world_cam))
        d = localizer.localize(q).to_dict()
        d.pop("timings_ms")
        out.append(d)
    return out


def test_query_on_workers_equals_the_local_answer(client, fr1_map, fr1_dir, tmp_path):
    from reloc.distributed.cluster import shard_client

    local = load_localizer(fr1_map)
    seq = load_sequence(fr1_dir)
    frames = [seq.frames[int(i)] for i in local.data.heldout.index[::8]]
    remote = shard_client(fr1_map, client)
    a, b = _answers(local, fr1_dir, frames), _answers(remote, fr1_dir, frames)
    for x, y in zip(a, b, strict=True):
        if y["best_frame"]:
            assert y["best_frame"].pop("shard") == "fr1"
        assert x == y
    assert sum(x["status"] == "localized" for x in a) >= len(frames) - 1
    r = remote.localize(QueryInput(read_gray(fr1_dir / frames[0].rgb)))
    assert set(r.timings_ms["retrieve_shards"]) == {"fr1"}
    # the CLI: a one-shard manifest on the cluster answers as the map does
    manifest = write_manifest(tmp_path / "one.mapset.json", [fr1_map])
    img = str(fr1_dir / frames[1].rgb)
    ja = json.loads(run_cli("query", img, "--map", str(fr1_map), "--json").stdout)
    res = run_cli("query", img, "--map", str(manifest), "--json", "--scheduler",
                  client.scheduler.address)
    assert res.exit_code == 0, res.output
    jb = json.loads(res.stdout)
    jb["best_frame"].pop("shard")
    ja.pop("timings_ms"), jb.pop("timings_ms")
    assert same_answer(ja, jb), (ja, jb)  # (the one-shot CLI refines in numpy: to rounding)


def test_two_shards_on_workers_answer_from_the_right_shard(client, fr1_map, fr1_dir,
                                                           synth_dir, tmp_path, monkeypatch):
    from reloc.core.errors import SchedulerError
    from reloc.distributed.cluster import shard_client

    synth = build_map(synth_dir, tmp_path / "synth.h5", jobs=1)
    local = load_localizer(fr1_map)

    def no_reading_here(*args, **kwargs):
        raise AssertionError("the client read a shard")

    with monkeypatch.context() as m:  # only the workers open the shard files
        m.setattr("reloc.mapfile.mapdb.read_map", no_reading_here)
        remote = shard_client(write_manifest(tmp_path / "two.mapset.json",
                                             [synth.path, fr1_map]), client)
    assert remote.data.n_frames == synth.n_mapped + local.data.n_frames
    assert len(remote.shards[1].data.features) == 0
    remote.camera = local.camera  # the queries' camera (the set's first shard is synthetic)
    seq = load_sequence(fr1_dir)
    for i in local.data.heldout.index[::25]:
        q = QueryInput(read_gray(fr1_dir / seq.frames[int(i)].rgb))
        a, b = local.localize(q), remote.localize(q)
        assert b.localized and b.shard == "fr1"
        assert b.best_frame == a.best_frame + synth.n_mapped
        np.testing.assert_array_equal(a.t_world_cam, b.t_world_cam)
        assert set(b.timings_ms["retrieve_shards"]) == {"synth", "fr1"}
    # a query whose task cannot be run is an error, not a missing answer
    def lost(*args, **kwargs):
        raise distributed.KilledWorker("task", "worker")

    monkeypatch.setattr(remote.client, "gather", lost)
    with pytest.raises(SchedulerError, match="failed after"):
        remote.localize(q)


def test_evaluate_on_workers_survives_a_killed_worker(client, fr1_map, fr1_dir):
    cfg = LocalizeConfig()
    local = evaluate(fr1_dir, fr1_map, config=cfg, every=4).summary
    killer = _kill_a_worker_when_busy(client, after_s=0.3)
    remote = evaluate(fr1_dir, fr1_map, config=cfg, every=4, client=client).summary
    killer.join()
    assert killer.killed is not None
    client.wait_for_workers(2, timeout=60)
    assert killer.killed not in client.run(os.getpid).values()
    assert remote["n_queries"] == local["n_queries"] > 10
    for k in ("n_localized", "trans_err_m", "rot_err_deg", "recall_at_1"):
        assert remote[k] == local[k], k


def test_cli_evaluate_on_workers_equals_the_local_one(client, fr1_map, fr1_dir, tmp_path):
    local = evaluate(fr1_dir, fr1_map, every=9, limit=6).summary
    res = run_cli("evaluate", str(fr1_dir), "--map", str(fr1_map), "--every", "9", "--limit",
                  "6", "--json", "--no-plots", "-o", str(tmp_path / "rep"), "--scheduler",
                  client.scheduler.address)
    assert res.exit_code == 0, res.output
    remote = json.loads(res.stdout)
    assert remote["n_queries"] == local["n_queries"] == 6
    for k in ("n_localized", "trans_err_m", "rot_err_deg"):
        assert remote[k] == local[k], k
    assert remote["map"]["n_shards"] == 1


def test_build_survives_a_killed_worker(client, fr1_dir, tmp_path):
    a = build_map(fr1_dir, tmp_path / "a.h5", range_s=(0, 2), jobs=1, index="none")
    killer = _kill_a_worker_when_busy(client, after_s=0.1)
    b = build_map(fr1_dir, tmp_path / "b.h5", range_s=(0, 2), index="none",
                  scheduler=client)
    killer.join()
    assert killer.killed is not None
    client.wait_for_workers(2, timeout=60)
    assert_same_map(a.path, b.path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.h5", "b.h5"]  # no partial file


def test_without_dask_scheduler_is_a_one_line_error(synth_dir, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed fails
    res = run_cli("build-map", str(synth_dir), "-o", str(tmp_path / "m.h5"),
                  "--scheduler", "local:2")
    assert_one_line_error(res, "dask.distributed", 'pip install "reloc[distributed]"')
    assert not (tmp_path / "m.h5").exists()
    res = run_cli("build-map", str(synth_dir), "-o", str(tmp_path / "m.h5"), "--send-images")
    assert res.exit_code == 2 and "--send-images needs --scheduler" in res.output


def test_a_bad_local_cluster_size_is_a_one_line_error(synth_dir, tmp_path):
    res = run_cli("build-map", str(synth_dir), "-o", str(tmp_path / "m.h5"),
                  "--scheduler", "local:0")
    assert_one_line_error(res, "local:0", "N >= 1")
    assert not (tmp_path / "m.h5").exists()


def test_error_on_a_worker_is_the_error_of_the_local_build(client, fr1_dir, tmp_path):
    import cv2
    from helpers import make_mini_sequence

    from reloc.core.errors import ImageError

    s = make_mini_sequence(fr1_dir, tmp_path / "rgbd_dataset_freiburg1_mini", n_frames=6)
    bad = s.root / s.depth[3]
    cv2.imwrite(str(bad), np.full((480, 640), 100, np.uint8))  # 8-bit, not a depth PNG
    errors = []
    for kw in ({"jobs": 1}, {"scheduler": client}, {"scheduler": client, "send_images": True}):
        with pytest.raises(ImageError) as exc:
            build_map(s.root, tmp_path / "m.h5", index="none", **kw)
        errors.append(str(exc.value))
        assert not (tmp_path / "m.h5").exists()
    assert errors[0] == errors[1] == errors[2]
    assert str(bad) in errors[0] and "expected 16-bit" in errors[0]


def test_a_damaged_shard_on_a_worker_is_a_one_line_error(client, fr1_map, fr1_dir, tmp_path):
    folder = tmp_path / "set"
    folder.mkdir()
    (folder / "a.h5").symlink_to(fr1_map)
    (folder / "b.h5").write_bytes(b"not a map at all" * 64)
    img = str(fr1_dir / read_map(fr1_map).heldout.rgb[0])
    res = run_cli("query", img, "--map", str(folder), "--scheduler", client.scheduler.address)
    assert_one_line_error(res, "b.h5", "not an HDF5 map file")
