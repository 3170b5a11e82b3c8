"""``reloc track`` and ``reloc.Tracker`` on the shared TUM frames, against a map of every
10th fr1_xyz frame: the whole recording tracked (poses vs ground truth, evo's ATE), a
stream with 30 black frames and frames of another scene (lost, then relocalized), and
the same frames as a ROS 1 / ROS 2 bag and as an MJPG video (the same trajectory)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from reloc.cli.main import cli
from reloc.io.tum import read_file_list, read_trajectory

TOPIC = "/camera/rgb/image_color"


@pytest.fixture(scope="module")
def map_s10(tmp_path_factory, fr1_dir: Path) -> Path:
    from reloc.build.builder import build_map

    out = tmp_path_factory.mktemp("track") / "fr1-s10.h5"
    build_map(fr1_dir, out, stride=10, jobs=2)
    return out


def _track(args: list[str]) -> dict:
    res = CliRunner().invoke(cli, ["track", *args, "-q"])
    assert res.exit_code == 0, res.output
    out = Path(args[args.index("-o") + 1])
    return json.loads((out / "summary.json").read_text())


def _frames(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "frames.jsonl").read_text().splitlines()]


def _fr1_list(fr1_dir: Path) -> list[tuple[float, Path]]:
    stamps, names = read_file_list(fr1_dir / "rgb.txt")
    return [(float(s), fr1_dir / n) for s, n in zip(stamps, names, strict=True)]


# ---------------------------------------------------------------- the whole recording


def test_track_fr1_whole_recording(tmp_path, fr1_dir, map_s10):
    """Every frame of fr1_xyz (266, ~10 Hz) from the folder: posed, accurate, and the
    summary's numbers agree with the per-frame lines and the trajectory file."""
    out = tmp_path / "fr1"
    s = _track([str(fr1_dir), "--map", str(map_s10), "-o", str(out)])
    assert s["n_frames"] == 266
    assert s["posed_rate"] >= 0.99
    assert s["n_relocalized"] >= 1 and s["n_tracked"] >= 250
    assert s["n_off_10cm_10deg"] == 0
    assert s["ate_m"]["rmse"] <= 0.015
    # evo's APE over the same pairs is our own RMSE of the centre distances
    assert s["ate_m"]["rmse"] == pytest.approx(s["trans_err_m"]["rmse"], abs=1e-9)
    frames = _frames(out)
    assert len(frames) == 266
    assert [f["status"] for f in frames][0] == "relocalized"
    traj = read_trajectory(out / "trajectory.txt")
    assert len(traj) == s["n_posed"]
    gt = read_trajectory(fr1_dir / "groundtruth.txt")
    from reloc.io.tum import interpolate_poses

    gt_at, valid = interpolate_poses(gt, traj.timestamps_s, 0.02)
    err = np.linalg.norm(traj.positions_xyz[valid] - gt_at[valid, :3], axis=1)
    assert np.sqrt(np.mean(err ** 2)) == pytest.approx(s["ate_m"]["rmse"], abs=1e-5)
    for f in frames:
        if f["t_world_cam"] is None:
            assert f["position_cov_m2"] is None
            continue
        cov = np.array(f["position_cov_m2"])
        assert cov.shape == (3, 3) and np.allclose(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() > 0
        assert np.sqrt(np.linalg.eigvalsh(cov).max()) <= 0.05
        assert f["timings_ms"]["total"] > 0
    tracked = [f for f in frames if f["status"] == "tracked"]
    assert all(f["timings_ms"]["relocalize"] == 0 for f in tracked)  # no retrieval


def test_tracked_frames_by_either_detector(tmp_path, fr1_dir, map_s10):
    """Tracked frames extract with OpenCV's detector by default and with the map's own
    (grid) detector on request: the first 60 fr1 frames posed and accurate either way, the
    keypoints of tracked frames differing (the first, relocalized, frame extracts as the
    map did in both)."""
    from reloc.localization.tracker import TrackConfig

    runs = {}
    for det in ("opencv", "map"):
        out = tmp_path / det
        s = _track([str(fr1_dir), "--map", str(map_s10), "-o", str(out), "--limit", "60",
                    "--track-detector", det])
        assert s["n_frames"] == 60 and s["posed_rate"] == 1.0 and s["n_off_10cm_10deg"] == 0
        assert s["ate_m"]["rmse"] <= 0.015
        runs[det] = _frames(out)
    a, b = runs["opencv"], runs["map"]
    assert a[0]["status"] == b[0]["status"] == "relocalized"
    assert a[0]["t_world_cam"] == b[0]["t_world_cam"]
    assert a[1]["status"] == b[1]["status"] == "tracked"
    assert a[1]["t_world_cam"] != b[1]["t_world_cam"]  # (other keypoints, another refinement)
    with pytest.raises(ValueError, match="detector"):
        TrackConfig(detector="sift")


# ------------------------------------------------------- losses and relocalization


def test_black_frames_and_another_scene(tmp_path, fr1_dir, fr3_dir, map_s10):
    """An image folder: 15 fr3_teddy frames, 30 fr1 frames, 30 black frames, 30 fr1 frames
    (named by number, so ordered by name and stamped at --fps). The other scene and the
    black frames get no pose; fr1 is entered and resumed by relocalization within 3
    frames, then tracked."""
    import os

    stamps3, names3 = read_file_list(fr3_dir / "rgb.txt")
    fr1 = _fr1_list(fr1_dir)
    src = tmp_path / "stream"
    src.mkdir()
    kinds: list[tuple[str, int]] = []  # (what, fr1 index) per frame
    sources: list[Path | None] = [fr3_dir / n for n in names3[:15]]
    kinds += [("other", -1)] * 15
    sources += [p for _, p in fr1[:30]]
    kinds += [("fr1", i) for i in range(30)]
    sources += [None] * 30
    kinds += [("black", -1)] * 30
    sources += [p for _, p in fr1[60:90]]
    kinds += [("fr1", i) for i in range(60, 90)]
    black = np.zeros((480, 640), np.uint8)
    for i, p in enumerate(sources):
        target = src / f"{i:06d}.png"
        if p is None:
            cv2.imwrite(str(target), black)
        else:
            os.symlink(p, target)
    out = tmp_path / "out"
    s = _track([str(src), "--map", str(map_s10), "-o", str(out), "--fps", "10"])
    frames = _frames(out)
    assert s["n_frames"] == len(frames) == 105
    assert s["groundtruth"] is False and "ate_m" not in s
    status = [f["status"] for f in frames]
    assert all(f["t_world_cam"] is None for f in frames[:15])  # the other scene
    assert all(status[i] == "lost" and frames[i]["t_world_cam"] is None
               for i in range(45, 75))  # black
    first_in = next(i for i in range(15, 45) if frames[i]["t_world_cam"] is not None)
    assert first_in <= 17 and status[first_in] == "relocalized"
    back = next(i for i in range(75, 105) if frames[i]["t_world_cam"] is not None)
    assert back <= 77 and status[back] == "relocalized"
    posed_fr1 = [i for i in range(first_in, 105) if kinds[i][0] == "fr1"]
    assert all(frames[i]["t_world_cam"] is not None for i in posed_fr1 if i >= back or
               i < 45)
    assert status.count("tracked") >= 50
    gt = read_trajectory(fr1_dir / "groundtruth.txt")
    from reloc.io.tum import interpolate_poses

    idx = [i for i in posed_fr1 if frames[i]["t_world_cam"] is not None]
    gt_at, valid = interpolate_poses(gt, np.array([fr1[kinds[i][1]][0] for i in idx]), 0.02)
    est = np.array([frames[i]["t_world_cam"] for i in idx])
    assert valid.sum() >= len(idx) - 2  # (a few frames lack ground truth within 20 ms)
    err = np.linalg.norm(est[valid, :3] - gt_at[valid, :3], axis=1)
    assert err.max() < 0.10 and np.sqrt(np.mean(err ** 2)) < 0.02


# -------------------------------------------------------------------- bags and video


def _rgb(path: Path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _write_bag(path: Path, frames: list[tuple[float, Path]], ros2: bool) -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    Image, Header = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    if ros2:
        from rosbags.rosbag2 import Writer as Writer2

        writer = Writer2(path, version=9)
    else:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
    with writer:
        conn = writer.add_connection(TOPIC, Image.__msgtype__, typestore=ts)
        other = writer.add_connection("/other", "std_msgs/msg/String", typestore=ts)
        String = ts.types["std_msgs/msg/String"]
        for i, (stamp, p) in enumerate(frames):
            sec = int(stamp)
            nsec = int(round((stamp - sec) * 1e6)) * 1000
            header = (Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="cam") if ros2 else
                      Header(seq=i, stamp=Time(sec=sec, nanosec=nsec), frame_id="cam"))
            rgb = _rgb(p)
            msg = Image(header=header, height=480, width=640, encoding="rgb8",
                        is_bigendian=0, step=640 * 3, data=rgb.reshape(-1))
            t_ns = sec * 10 ** 9 + nsec
            ser = ts.serialize_cdr if ros2 else ts.serialize_ros1
            writer.write(conn, t_ns, ser(msg, Image.__msgtype__))
            writer.write(other, t_ns + 1, ser(String(data="x"), String.__msgtype__))


@pytest.fixture(scope="module")
def folder_40(tmp_path_factory, fr1_dir, map_s10) -> Path:
    """The first 40 fr1 frames tracked from the folder (--limit 40)."""
    out = tmp_path_factory.mktemp("track") / "folder40"
    s = _track([str(fr1_dir), "--map", str(map_s10), "-o", str(out), "--limit", "40"])
    assert s["n_frames"] == 40 and s["n_posed"] >= 39
    return out


@pytest.mark.parametrize("ros2", [False, True], ids=["ros1", "ros2"])
def test_bag_gives_the_folder_trajectory(tmp_path, fr1_dir, map_s10, folder_40, ros2):
    n = 40 if not ros2 else 12
    bag = tmp_path / ("fr1" if ros2 else "fr1.bag")
    _write_bag(bag, _fr1_list(fr1_dir)[:n], ros2)
    out = tmp_path / "bag"
    s = _track([str(bag), "--map", str(map_s10), "-o", str(out), "--topic", TOPIC,
                "--groundtruth", str(fr1_dir / "groundtruth.txt")])
    assert s["source"]["kind"] == "bag" and s["n_frames"] == n
    assert s["groundtruth"] and s["n_off_10cm_10deg"] == 0
    ours = read_trajectory(out / "trajectory.txt")
    ref = read_trajectory(folder_40 / "trajectory.txt")
    keep = np.isin(np.round(ref.timestamps_s, 6), np.round(ours.timestamps_s, 6))
    assert len(ours) == keep.sum() >= n - 1
    np.testing.assert_allclose(ours.timestamps_s, ref.timestamps_s[keep], atol=1e-6)
    assert np.abs(ours.positions_xyz - ref.positions_xyz[keep]).max() <= 1e-3
    # the bag has two topics: without --topic the image topic is found; a wrong one is an error
    res = CliRunner().invoke(cli, ["track", str(bag), "--map", str(map_s10), "-o",
                                   str(tmp_path / "x"), "--topic", "/nope", "-q"])
    assert res.exit_code == 2 and "/nope" in res.output and TOPIC in res.output
    assert "Traceback" not in res.output


def test_video_tracks(tmp_path, fr1_dir, map_s10, folder_40):
    """An MJPG .avi of the first 40 frames (10 fps): the video's stamps are its own
    (--start-time), so the poses are compared with the folder's frame by frame."""
    video = tmp_path / "fr1.avi"
    frames = _fr1_list(fr1_dir)[:40]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    assert writer.isOpened()
    for _, p in frames:
        writer.write(cv2.imread(str(p), cv2.IMREAD_COLOR))
    writer.release()
    out = tmp_path / "video"
    s = _track([str(video), "--map", str(map_s10), "-o", str(out), "--start-time", "100"])
    assert s["source"]["kind"] == "video" and s["n_frames"] == 40
    assert s["n_posed"] >= 39
    lines = _frames(out)
    assert lines[0]["timestamp"] == pytest.approx(100.0)
    assert lines[10]["timestamp"] == pytest.approx(101.0)
    ref = {round(f["timestamp"], 6): f for f in _frames(folder_40)}
    ref_list = [ref[round(st, 6)] for st, _ in frames]
    d = [np.linalg.norm(np.subtract(a["t_world_cam"][:3], b["t_world_cam"][:3]))
         for a, b in zip(lines, ref_list, strict=True)
         if a["t_world_cam"] is not None and b["t_world_cam"] is not None]
    assert len(d) >= 38 and max(d) < 0.03


# ----------------------------------------------------------------- pieces and errors


def test_position_cov_is_the_centre_covariance():
    """position_cov_m2 = R^T Sigma_vv R against samples of the exact camera centre under
    the perturbation X_cam' = exp(w) X_cam + v (with rotation noise and cross terms)."""
    from reloc.core.geometry import RefinedPose
    from reloc.localization.tracker import position_cov_m2

    rng = np.random.default_rng(0)
    R = cv2.Rodrigues(np.array([0.3, -1.1, 0.7]))[0]
    t = np.array([0.5, -1.0, 2.0])
    A = rng.normal(size=(6, 6)) * 1e-3
    cov = A @ A.T
    ref = RefinedPose(R, t, np.ones(10, bool), cov)
    C0 = -R.T @ t
    samples = []
    for x in rng.multivariate_normal(np.zeros(6), cov, size=20000):
        dR = cv2.Rodrigues(x[:3])[0]
        R2, t2 = dR @ R, dR @ t + x[3:]
        samples.append(-R2.T @ t2 - C0)
    empirical = np.cov(np.array(samples).T)
    np.testing.assert_allclose(position_cov_m2(ref, 0.0), empirical, rtol=0.1,
                               atol=0.05 * np.abs(empirical).max())
    # the rotation block does not enter (a bigger one leaves the result as it was)
    cov2 = cov.copy()
    cov2[:3, :3] *= 100
    np.testing.assert_allclose(position_cov_m2(RefinedPose(R, t, ref.inliers, cov2), 0.0),
                               position_cov_m2(ref, 0.0))
    # the map's own error adds on every axis
    np.testing.assert_allclose(position_cov_m2(ref, 0.01), position_cov_m2(ref, 0.0)
                               + 1e-4 * np.eye(3))
    assert position_cov_m2(RefinedPose(R, t, ref.inliers, np.full((6, 6), np.inf)),
                           0.0) is None


def test_track_errors(tmp_path, map_s10):
    bad = tmp_path / "notes.txt"
    bad.write_text("x")
    for source, words in ((bad, "unknown source file type"),
                          (tmp_path / "missing", "source not found"),
                          (tmp_path, "holds no images")):
        res = CliRunner().invoke(cli, ["track", str(source), "--map", str(map_s10), "-o",
                                       str(tmp_path / "o"), "-q"])
        assert res.exit_code == 2, res.output
        assert words in res.output and "Traceback" not in res.output
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "mine.txt").write_text("keep")
    res = CliRunner().invoke(cli, ["track", str(tmp_path), "--map", str(map_s10), "-o",
                                   str(tmp_path / "o"), "-q"])
    assert res.exit_code == 2 and "not a reloc track output" in res.output


# ------------------------------------------------------------------ the service session


def test_service_track_session(fr1_dir, map_s10):
    """POST /v1/track/{session}: one frame per request, the answers of a local Tracker;
    sessions are independent, end with DELETE and expire when idle."""
    pytest.importorskip("httpx", reason="pip install -e '.[test]' (the serve extra)")
    import time

    from starlette.testclient import TestClient

    from reloc.io.images import read_gray
    from reloc.localization.localize import QueryInput, load_localizer
    from reloc.localization.tracker import Tracker
    from reloc.service.app import ServeConfig, Service, create_app

    frames = _fr1_list(fr1_dir)[:8]
    tracker = Tracker(load_localizer(map_s10))
    ref = [tracker.track(QueryInput(read_gray(p), name=p.name, timestamp_s=st))
           for st, p in frames]
    service = Service(lambda: load_localizer(map_s10), map_s10,
                      ServeConfig(processes=False, workers=1))
    app = create_app(service)

    def post(client, session, i, **params):
        st, p = frames[i]
        return client.post(f"/v1/track/{session}", content=p.read_bytes(),
                           headers={"Content-Type": "image/png"},
                           params={"timestamp": repr(st), "name": p.name, **params})

    with TestClient(app) as client:
        deadline = time.monotonic() + 60
        while client.get("/v1/health").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        got = [post(client, "cam-1", i).json() for i in range(len(frames))]
        assert [g["status"] for g in got] == [r.status for r in ref]
        assert got[0]["status"] == "relocalized" and got[-1]["status"] == "tracked"
        for g, r in zip(got, ref, strict=True):
            assert g["session"] == "cam-1" and g["timestamp"] == pytest.approx(r.timestamp_s)
            np.testing.assert_allclose(g["t_world_cam"], r.t_world_cam, atol=1e-9)
        assert post(client, "cam-2", 5).json()["status"] == "relocalized"  # its own motion
        assert post(client, "cam-1", 7).json()["status"] == "tracked"
        r = post(client, "cam-1", 7, top_k="3")
        assert r.status_code == 422 and r.json()["where"] == "top_k"
        r = post(client, "bad id!", 0)
        assert r.status_code == 422 and r.json()["where"] == "session"
        assert client.delete("/v1/track/cam-1").status_code == 200
        assert client.delete("/v1/track/cam-1").status_code == 404
        assert post(client, "cam-1", 7).json()["status"] == "relocalized"  # a new session
        assert "/v1/track/{session}" in client.get("/openapi.json").json()["paths"]


def test_track_sessions_expire_and_are_bounded(map_s10):
    from reloc.localization.localize import load_localizer
    from reloc.service.handler import HTTPError
    from reloc.service.track import TrackSessions

    now = [0.0]
    loc = load_localizer(map_s10)
    sessions = TrackSessions(lambda: loc, ttl_s=10.0, max_sessions=2, clock=lambda: now[0])
    a = sessions.get("a")
    now[0] = 5.0
    sessions.get("b")
    assert sessions.get("a") is a and len(sessions) == 2
    with pytest.raises(HTTPError) as err:
        sessions.get("c")
    assert err.value.status == 503
    now[0] = 15.5  # b idle 10.5 s, a 10.5 s too
    assert sorted(sessions.expire()) == ["a", "b"] and len(sessions) == 0
    assert sessions.get("a") is not a  # a new session: its next frame is relocalized


def test_projection_search_parts_equal_the_whole(fr1_dir, map_s10):
    """The tracker combines per-frame searches (``concatenate``) and searches a subset of
    the points first: the same matches as one search over the frames / over those points."""
    from reloc.core.geometry import cam_from_world
    from reloc.io.images import read_gray
    from reloc.localization.localize import load_localizer
    from reloc.localization.localmap import ProjectionSearch

    loc = load_localizer(map_s10)
    data, cam = loc.data, loc.camera
    _, path = _fr1_list(fr1_dir)[1]
    feats = loc.extract(read_gray(path))
    R, t = cam_from_world(data.frames.t_world_cam[0])
    frames = np.array([0, 1, 2])
    size = (cam.width, cam.height)
    whole = ProjectionSearch(feats, data, frames, cam.K, size)
    parts = [ProjectionSearch(feats, data, np.array([f]), cam.K, size) for f in frames]
    other = loc.extract(read_gray(_fr1_list(fr1_dir)[2][1]))
    combined = ProjectionSearch.concatenate(
        [ProjectionSearch(other, data, np.array([f]), cam.K, size) for f in frames], feats)

    def key(m):
        return sorted(map(tuple, m.tolist()))

    ref = whole.search(R, t, radius_px=15.0)
    assert len(ref) > 100
    assert key(combined.search(R, t, radius_px=15.0)) == key(ref)
    assert key(ProjectionSearch.concatenate(parts, feats).search(R, t, radius_px=15.0)) == \
        key(ref)
    keep = np.isin(whole.rows, ref[::2, 1])
    sub = whole.subset(keep).search(R, t, radius_px=15.0)
    assert set(sub[:, 1]) <= set(whole.rows[keep]) and len(sub) >= 0.5 * keep.sum()
