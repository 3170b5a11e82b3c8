"""reloc query on held-out frames of the shared sequences, no-match cases and depth."""

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from reloc.cli.main import cli
from reloc.mapfile.mapdb import read_map

RETRIEVAL = "index"


def _query(args):
    return CliRunner().invoke(cli, ["query", *map(str, args)], catch_exceptions=False)


def _heldout_results(map_path, seq_dir):
    data = read_map(map_path)
    paths = [seq_dir / r for r in data.heldout.rgb]
    res = _query([*paths, "--map", map_path, "--json", "--retrieval", RETRIEVAL,
                  "--groundtruth", seq_dir / "groundtruth.txt"])
    assert res.exit_code == 0, res.output
    rows = [json.loads(line) for line in res.stdout.splitlines() if line.startswith("{")]
    assert len(rows) == len(paths)
    return data, rows


@pytest.fixture(scope="module", params=["fr1", "fr3"])
def heldout(request, fr1_map, fr3_map, fr1_dir, fr3_dir):
    if request.param == "fr1":
        return _heldout_results(fr1_map, fr1_dir)
    return _heldout_results(fr3_map, fr3_dir)


def test_heldout_frames_are_localized_accurately(heldout):
    data, rows = heldout
    with_gt = [r for r in rows if r["gt"] is not None or r["status"] == "no_match"]
    localized = [r for r in with_gt if r["status"] == "localized"]
    assert len(localized) >= 0.95 * len(with_gt)
    trans = np.array([r["gt"]["trans_err_m"] for r in localized])
    rot = np.array([r["gt"]["rot_err_deg"] for r in localized])
    assert np.median(trans) <= 0.02
    assert np.median(rot) <= 1.0
    assert trans.max() < 0.25 and rot.max() < 10.0  # no false accept among true scenes
    # the best view's own inliers are among its matches; the pooled pose has at least as many
    for r in localized:
        assert 50 <= r["n_inliers_best_view"] <= r["n_matches"]
        assert r["n_inliers"] >= r["n_inliers_best_view"]


def test_best_view_is_a_sequence_neighbour(heldout):
    data, rows = heldout
    loc = [r for r in rows if r["status"] == "localized" and r["gt"]]
    dist = np.array([r["gt"]["view_distance_m"] for r in loc])
    theta = np.array([r["gt"]["theta_deg"] for r in loc])
    assert np.median(dist) < 0.10 and np.median(theta) < 5.0
    # the paper's relative rotations agree with ground truth
    h = [r["gt"]["homography_rot_err_deg"] for r in loc if "homography_rot_err_deg" in r["gt"]]
    e = [r["gt"]["essential_rot_err_deg"] for r in loc if "essential_rot_err_deg" in r["gt"]]
    assert len(h) > 0.9 * len(loc) and np.median(h) < 3.0
    assert len(e) > 0.9 * len(loc) and np.median(e) < 3.0


def test_distance_from_constant_depth_is_one_metre(tmp_path, fr1_map, fr1_dir):
    data = read_map(fr1_map)
    img = fr1_dir / data.heldout.rgb[1]
    depth = tmp_path / "depth.png"
    cv2.imwrite(str(depth), np.full((480, 640), 5000, np.uint16))
    res = _query([img, "--map", fr1_map, "--depth", depth, "--json",
                  "--retrieval", RETRIEVAL])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout.splitlines()[0])
    assert d["status"] == "localized"
    assert d["distance_m"] == pytest.approx(1.0)
    assert d["distance_centre_m"] == pytest.approx(1.0)
    assert d["distance_source"] == "query_depth"


def test_distance_without_depth_comes_from_map_points(fr1_map, fr1_dir):
    data = read_map(fr1_map)
    img = fr1_dir / data.heldout.rgb[2]
    res = _query([img, "--map", fr1_map, "--json", "--retrieval", RETRIEVAL])
    d = json.loads(res.stdout.splitlines()[0])
    assert d["distance_source"] == "map_points"
    # fr1_xyz looks at a desk about 1-2 m away
    assert 0.5 < d["distance_m"] < 2.5


def test_other_scene_noise_and_blank_are_no_match(tmp_path, fr1_map, fr3_dir):
    rng = np.random.default_rng(0)
    noise = tmp_path / "noise.png"
    cv2.imwrite(str(noise), rng.integers(0, 256, (480, 640, 3), dtype=np.uint8))
    white = tmp_path / "white.png"
    cv2.imwrite(str(white), np.full((480, 640, 3), 255, np.uint8))
    teddy = sorted((fr3_dir / "rgb").iterdir())[::20]
    for img in [noise, white, *teddy]:
        res = _query([img, "--map", fr1_map, "--json", "--retrieval", RETRIEVAL])
        assert res.exit_code == 3, res.output
        d = json.loads(res.stdout.splitlines()[0])
        assert d["status"] == "no_match" and d["pose"] is None
        assert d["reason"].startswith(("too few features", "too few matches", "too few inliers"))
    d = json.loads(_query([white, "--map", fr1_map, "--json"]).stdout.splitlines()[0])
    assert d["reason"].startswith("too few features")


def test_single_image_exit_code_and_human_output(fr1_map, fr1_dir, tmp_path):
    data = read_map(fr1_map)
    img = fr1_dir / data.heldout.rgb[3]
    draw = tmp_path / "fig.png"
    res = _query([img, "--map", fr1_map, "--draw", draw, "--retrieval", RETRIEVAL])
    assert res.exit_code == 0, res.output
    assert "status       localized" in res.output and "t_world_cam" in res.output
    pic = cv2.imread(str(draw))
    assert pic.shape == (480, 1280, 3)


def test_two_threads_give_the_same_answers(fr1_map, fr1_dir):
    """threads=2 (ORB levels, their index search and votes counted per chunk, the search
    by projection and the first candidate's two-view geometry shared with pool threads)
    answers exactly as one thread does."""
    from reloc.io.images import read_gray
    from reloc.io.tum import load_sequence
    from reloc.localization.localize import LocalizeConfig, QueryInput, load_localizer

    one = load_localizer(fr1_map, LocalizeConfig(threads=1))
    two = load_localizer(fr1_map, LocalizeConfig(threads=2))
    seq = load_sequence(fr1_dir)
    frames = [seq.frames[int(i)] for i in one.data.heldout.index[::9]]
    n_localized = 0
    for f in frames:
        img = read_gray(fr1_dir / f.rgb)
        a = one.localize(QueryInput(img)).to_dict()
        b = two.localize(QueryInput(img)).to_dict()
        a.pop("timings_ms"), b.pop("timings_ms")
        assert a == b
        n_localized += a["status"] == "localized"
    assert n_localized >= len(frames) - 1


def test_maps_of_format_1_and_2_give_the_same_answers(fr1_map, fr1_dir, tmp_path):
    """The map written as format version 2 (faiss' index blob, stored depth and camera
    points) and converted to version 1 answers every query as the version-3 map does
    (its index scanned by reloc's kernel, depth derived from the world points)."""
    from helpers import as_format_version_1, as_format_version_2

    from reloc.io.images import read_gray
    from reloc.localization.localize import Localizer, QueryInput

    v2 = as_format_version_2(fr1_map, tmp_path / "v2.h5")
    v1 = tmp_path / "v1.h5"
    as_format_version_1(v2, v1)
    maps = [read_map(p) for p in (fr1_map, v2, v1)]
    assert [m.format_version for m in maps] == [3, 2, 1]
    assert maps[1].index_blob is not None and maps[0].index_arrays is not None
    assert fr1_map.stat().st_size < 0.65 * v2.stat().st_size
    locs = [Localizer(m) for m in maps]
    for i in range(0, len(maps[0].heldout), 4):
        image = read_gray(fr1_dir / maps[0].heldout.rgb[i])
        r3, r2, r1 = (loc.localize(QueryInput(image)) for loc in locs)
        for r in (r2, r1):
            assert (r.status, r.best_frame, r.n_inliers) == (r3.status, r3.best_frame,
                                                             r3.n_inliers)
            if r3.t_world_cam is not None:
                np.testing.assert_allclose(r.t_world_cam, r3.t_world_cam, rtol=0, atol=1e-9)
