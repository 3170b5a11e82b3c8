"""Bad input through the CLI: one error model, one line, the right exit code.

Every case runs ``reloc`` in-process (click's CliRunner) and checks the exit code,
the message (naming the file, and the line where there is one), that no traceback
was printed, and -- for build-map -- that no map (and no partial map) was written.
Sequences are a few frames of fr1_xyz copied into a temporary folder.
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from helpers import (  # noqa: F401 - faiss_single_thread is an autouse fixture
    assert_error,
    assert_one_line_error,
    assert_usage_error,
    faiss_single_thread,
    make_mini_sequence,
    run_cli,
    stderr_of,
    write_png,
)

from reloc.core.errors import (
    CameraError,
    FormatError,
    ImageError,
    MapError,
    RelocError,
    SequenceError,
)

SEQ_NAME = "rgbd_dataset_freiburg1_mini"  # "freiburg1" in the name selects the fr1 camera


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture
def seq(tmp_path, fr1_dir):
    """A 3-frame copy of fr1_xyz (rgb.txt data rows on lines 3-5, groundtruth from line 2)."""
    return make_mini_sequence(fr1_dir, tmp_path / SEQ_NAME, n_frames=3)


@pytest.fixture(scope="module")
def mini(tmp_path_factory, fr1_dir):
    """A 6-frame sequence and its map (queries against it take ~50 ms)."""
    from reloc.build.builder import build_map

    root = tmp_path_factory.mktemp("mini")
    s = make_mini_sequence(fr1_dir, root / SEQ_NAME, n_frames=6)
    build_map(s.root, root / "mini.h5", jobs=1)
    return s, root / "mini.h5"


@pytest.fixture
def out(tmp_path) -> Path:
    return tmp_path / "out" / "map.h5"


def build(root, out: Path, *extra):
    out.parent.mkdir(parents=True, exist_ok=True)
    return run_cli("build-map", root, "-o", out, "--jobs", "1", "-q", *extra)


def assert_no_map(out: Path) -> None:
    assert not out.exists(), f"{out} was written"
    assert not list(out.parent.glob(f".{out.name}.partial-*")), "a partial map was left"


def query(*args):
    return run_cli("query", "--retrieval", "exact", *args)


def data_line(path: Path, k: int) -> int:
    """1-based line number of the k-th data row (0-based) of a TUM text file."""
    rows = [i for i, ln in enumerate(path.read_text().splitlines(), start=1)
            if ln.strip() and not ln.startswith("#")]
    return rows[k]


def replace_row(path: Path, k: int, new: str) -> int:
    lines = path.read_text().splitlines()
    lineno = data_line(path, k)
    lines[lineno - 1] = new
    path.write_text("\n".join(lines) + "\n")
    return lineno


# ------------------------------------------------------------------------ error model


def test_error_str_format():
    e = MapError("map has no frames", where="m.h5", hint="rebuild it")
    assert str(e) == "m.h5: map has no frames (rebuild it)"
    assert str(SequenceError("x")) == "x"
    for cls in (FormatError, SequenceError, ImageError, CameraError, MapError):
        assert issubclass(cls, RelocError)


def test_library_raises_and_prints_nothing(tmp_path, capsys):
    from reloc.io.tum import load_sequence

    with pytest.raises(SequenceError, match="not found"):
        load_sequence(tmp_path / "nope")
    assert capsys.readouterr() == ("", "")


def test_library_rejects_invalid_option_values_with_value_error(tmp_path):
    from reloc.build.builder import build_map
    from reloc.localization.localize import LocalizeConfig

    with pytest.raises(ValueError):
        build_map(tmp_path, tmp_path / "m.h5", holdout_every=5, holdout_offset=5)
    with pytest.raises(ValueError):
        LocalizeConfig(ratio=0.0)


@pytest.mark.parametrize("where", ["before", "after", "env"])
def test_debug_shows_traceback_wherever_given(tmp_path, monkeypatch, where):
    missing = tmp_path / "nope.h5"
    args = ["info", str(missing)]
    if where == "before":
        args = ["--debug", *args]
    elif where == "after":
        args = [*args, "--debug"]
    else:
        monkeypatch.setenv("RELOC_DEBUG", "1")
    r = run_cli(*args)
    err = stderr_of(r)
    assert r.exit_code == 2, err
    assert "Traceback" in err and "MapError" in err
    assert err.strip().splitlines()[-1] == (f"reloc: error: {missing}: map file not found "
                                            "(build one with reloc build-map)")
    # the flag does not leak into the next run
    monkeypatch.delenv("RELOC_DEBUG", raising=False)
    assert_one_line_error(run_cli("info", str(missing)), "map file not found")


def test_unexpected_error_is_one_line_with_debug_hint(monkeypatch, tmp_path):
    import reloc.mapfile.mapdb

    def boom(path):
        raise RuntimeError("something broke\nover two lines")

    monkeypatch.setattr(reloc.mapfile.mapdb, "map_summary", boom)
    r = run_cli("info", tmp_path / "m.h5")
    err = assert_error(r, 1)
    assert err.strip() == ("reloc: internal error: RuntimeError: something broke over two "
                           "lines (rerun with --debug for the traceback)")
    r = run_cli("--debug", "info", tmp_path / "m.h5")
    assert r.exit_code == 1 and "Traceback" in stderr_of(r) and "RuntimeError" in stderr_of(r)


def test_keyboard_interrupt_exits_130(monkeypatch, tmp_path):
    import reloc.mapfile.mapdb

    def interrupted(path):
        raise KeyboardInterrupt

    monkeypatch.setattr(reloc.mapfile.mapdb, "map_summary", interrupted)
    r = run_cli("info", tmp_path / "m.h5")
    err = assert_error(r, 130)
    assert err.strip() == "reloc: interrupted"


# --------------------------------------------------------------------- sequence folder


def test_sequence_missing(out, tmp_path):
    assert_one_line_error(build(tmp_path / "nope", out), str(tmp_path / "nope"),
                          "sequence folder not found")
    assert_no_map(out)


def test_sequence_empty_folder(out, tmp_path):
    (tmp_path / "empty").mkdir()
    assert_one_line_error(build(tmp_path / "empty", out), "folder is empty")
    assert_no_map(out)


def test_sequence_is_a_file(out, tmp_path):
    f = tmp_path / "seq.txt"
    f.write_text("x")
    assert_one_line_error(build(f, out), str(f), "not a folder")
    assert_no_map(out)


@pytest.mark.parametrize("name", ["rgb.txt", "depth.txt", "groundtruth.txt"])
def test_sequence_list_missing(seq, out, name):
    (seq.root / name).unlink()
    assert_one_line_error(build(seq.root, out), str(seq.root), f"{name} is missing")
    assert_no_map(out)


def test_list_file_is_a_folder(seq, out):
    (seq.root / "depth.txt").unlink()
    (seq.root / "depth.txt").mkdir()
    assert_one_line_error(build(seq.root, out), str(seq.root / "depth.txt"), "is a folder")
    assert_no_map(out)


@pytest.mark.parametrize("n_cols", [7, 9])
def test_groundtruth_wrong_column_count(seq, out, n_cols):
    gt = seq.root / "groundtruth.txt"
    row = gt.read_text().splitlines()[2].split()
    row = row[:7] if n_cols == 7 else [*row, "0.0"]
    lineno = replace_row(gt, 1, " ".join(row))
    assert_one_line_error(build(seq.root, out), f"{gt}:{lineno}:", "expected 8 columns",
                          f"found {n_cols}")
    assert_no_map(out)


def test_rgb_list_wrong_column_count(seq, out):
    rgb = seq.root / "rgb.txt"
    lineno = replace_row(rgb, 0, f"1305031103.0 {seq.rgb[0]} extra")
    assert_one_line_error(build(seq.root, out), f"{rgb}:{lineno}:", "expected 2 columns",
                          "found 3")
    assert_no_map(out)


@pytest.mark.parametrize("token, what", [("12x.5", "not a number"), ("nan", "not finite"),
                                         ("inf", "not finite"), ("-Infinity", "not finite")])
def test_groundtruth_bad_number(seq, out, token, what):
    gt = seq.root / "groundtruth.txt"
    row = gt.read_text().splitlines()[3].split()
    row[2] = token
    lineno = replace_row(gt, 2, " ".join(row))
    line = assert_one_line_error(build(seq.root, out), f"{gt}:{lineno}:", what, repr(token),
                                 "column 3 (ty)")
    assert line.count("\n") == 0
    assert_no_map(out)


def test_rgb_timestamp_not_a_number(seq, out):
    rgb = seq.root / "rgb.txt"
    lineno = replace_row(rgb, 1, f"t1305031103 {seq.rgb[1]}")
    assert_one_line_error(build(seq.root, out), f"{rgb}:{lineno}:", "column 1 (timestamp)",
                          "not a number")
    assert_no_map(out)


def test_quaternion_far_from_unit_is_rejected(seq, out):
    gt = seq.root / "groundtruth.txt"
    row = gt.read_text().splitlines()[1].split()
    row[4:8] = ["0.5", "0.5", "0.5", "1.5"]
    lineno = replace_row(gt, 0, " ".join(row))
    assert_one_line_error(build(seq.root, out), f"{gt}:{lineno}:", "quaternion", "norm 1.732")
    assert_no_map(out)


def test_quaternion_near_unit_is_normalised():
    from reloc.io.tum import read_trajectory

    traj = read_trajectory(io.StringIO("# c\n1.0 0 0 0 0 0 0 1.004\n2.0 0 0 0 0.6 0 0 0.8\n"))
    np.testing.assert_allclose(np.linalg.norm(traj.quats_xyzw, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(traj.quats_xyzw[0], [0, 0, 0, 1])


@pytest.mark.parametrize("kind", ["duplicate", "decreasing"])
def test_unsorted_or_duplicate_timestamps(seq, out, kind):
    rgb = seq.root / "rgb.txt"
    first = rgb.read_text().splitlines()[data_line(rgb, 0) - 1].split()[0]
    stamp = first if kind == "duplicate" else f"{float(first) - 1:.6f}"
    lineno = replace_row(rgb, 1, f"{stamp} {seq.rgb[1]}")
    assert_one_line_error(build(seq.root, out), f"{rgb}:{lineno}:", f"{kind} timestamp",
                          "timestamps must increase")
    assert_no_map(out)


@pytest.mark.parametrize("which", ["rgb", "depth"])
def test_listed_image_missing_on_disk(seq, out, which):
    rel = (seq.rgb if which == "rgb" else seq.depth)[1]
    (seq.root / rel).unlink()
    lst = seq.root / f"{which}.txt"
    assert_one_line_error(build(seq.root, out), f"{lst}:{data_line(lst, 1)}:", rel,
                          "is missing on disk")
    assert_no_map(out)


def test_no_colour_frame_near_any_groundtruth(seq, out):
    gt = seq.root / "groundtruth.txt"
    rows = [r.split() for r in gt.read_text().splitlines()[1:]]
    gt.write_text("".join(f"{float(r[0]) + 100:.4f} {' '.join(r[1:])}\n" for r in rows))
    assert_one_line_error(build(seq.root, out), str(gt), "no colour frame has ground truth "
                          "within 0.02 s", "--max-dt")
    assert_no_map(out)


def test_non_utf8_bytes_in_a_list(seq, out):
    depth = seq.root / "depth.txt"
    lines = depth.read_bytes().split(b"\n")
    lines.insert(3, b"# caf\xe9 au lait")  # Latin-1, line 4
    depth.write_bytes(b"\n".join(lines))
    assert_one_line_error(build(seq.root, out), f"{depth}:4:", "not UTF-8", "0xe9")
    assert_no_map(out)


@pytest.mark.parametrize("style", ["crlf", "cr", "bom"])
def test_crlf_cr_and_bom_parse_fine(seq, out, style):
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        p = seq.root / name
        data = p.read_bytes()
        if style == "crlf":
            data = data.replace(b"\n", b"\r\n")
        elif style == "cr":
            data = data.replace(b"\n", b"\r")
        else:
            data = b"\xef\xbb\xbf" + data
        p.write_bytes(data)
    r = build(seq.root, out)
    assert r.exit_code == 0, stderr_of(r)
    assert out.is_file()


def test_rgb_list_without_rows(seq, out):
    (seq.root / "rgb.txt").write_text("# color images\n\n# nothing here\n")
    assert_one_line_error(build(seq.root, out), str(seq.root / "rgb.txt"), "lists no frames")
    assert_no_map(out)


def test_no_depth_frames_means_nothing_to_map(seq, out):
    (seq.root / "depth.txt").write_text("# depth maps\n")
    assert_one_line_error(build(seq.root, out), "no frame can be mapped")
    assert_no_map(out)


def test_unknown_camera_folder_name(seq, out, tmp_path):
    other = tmp_path / "my_sequence"
    seq.root.rename(other)
    assert_one_line_error(build(other, out), "cannot tell which camera", "--camera")
    assert_no_map(out)


# --------------------------------------------------------------------- images (build-map)


def _not_an_image(p: Path) -> None:
    p.write_text("this is not a PNG\n")


def _truncated(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:5000])


def _zero_bytes(p: Path) -> None:
    p.write_bytes(b"")


@pytest.mark.parametrize("which", ["rgb", "depth"])
@pytest.mark.parametrize("damage, message", [
    (_not_an_image, "not a readable"), (_truncated, "not a readable"),
    (_zero_bytes, "empty file (0 bytes)")])
def test_build_with_broken_image(seq, out, which, damage, message):
    rel = (seq.rgb if which == "rgb" else seq.depth)[1]
    damage(seq.root / rel)
    assert_one_line_error(build(seq.root, out), str(seq.root / rel), message)
    assert_no_map(out)


def test_build_with_8bit_depth(seq, out):
    p = write_png(seq.root / seq.depth[2], np.full((480, 640), 100, np.uint8))
    assert_one_line_error(build(seq.root, out), str(p), "depth image is uint8, expected 16-bit")
    assert_no_map(out)


def test_build_with_8bit_depth_through_worker_processes(seq, out):
    """The error raised in a worker process reaches the CLI as the same one line."""
    p = write_png(seq.root / seq.depth[2], np.full((480, 640), 100, np.uint8))
    out.parent.mkdir(parents=True, exist_ok=True)
    r = run_cli("build-map", seq.root, "-o", out, "--jobs", "2", "-q")
    assert_one_line_error(r, str(p), "expected 16-bit")
    assert_no_map(out)


def test_build_with_wrong_colour_size(seq, out):
    img = cv2.imread(str(seq.root / seq.rgb[0]))
    p = write_png(seq.root / seq.rgb[0], cv2.resize(img, (320, 240)))
    assert_one_line_error(build(seq.root, out), str(p), "image is 320x240",
                          "camera model expects 640x480", "--camera")
    assert_no_map(out)


def test_build_with_all_zero_depth_and_a_featureless_frame(seq, out):
    from reloc.mapfile.mapdb import read_map

    write_png(seq.root / seq.depth[0], np.zeros((480, 640), np.uint16))
    write_png(seq.root / seq.rgb[1], np.full((480, 640, 3), 255, np.uint8))
    r = build(seq.root, out)
    assert r.exit_code == 0, stderr_of(r)
    m = read_map(out)
    assert m.n_frames == 3
    sl0, sl1 = m.frame_slice(0), m.frame_slice(1)
    assert sl0.stop > sl0.start and np.isnan(m.features.depth_m[sl0]).all()
    assert sl1.stop == sl1.start  # no keypoints at all on a white frame


# ------------------------------------------------------------------------ images (query)


def test_query_featureless_image_is_no_match(mini, tmp_path):
    _, m = mini
    white = write_png(tmp_path / "white.png", np.full((480, 640, 3), 255, np.uint8))
    r = query(white, "--map", m, "--json")
    assert r.exit_code == 3, stderr_of(r)
    d = json.loads(r.stdout)
    assert d["status"] == "no_match" and "too few features" in d["reason"]
    assert stderr_of(r) == ""


@pytest.mark.parametrize("variant", ["gray", "color16", "bgra"])
def test_query_gray_16bit_and_4channel_images_work(mini, tmp_path, variant):
    s, m = mini
    img = cv2.imread(str(s.root / s.rgb[3]))
    if variant == "gray":
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    elif variant == "color16":
        img = img.astype(np.uint16) * 257
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    p = write_png(tmp_path / f"{variant}.png", img)
    r = query(p, "--map", m, "--json")
    assert r.exit_code == 0, stderr_of(r)
    assert json.loads(r.stdout)["status"] == "localized"


@pytest.mark.parametrize("damage, message", [
    (_not_an_image, "not a readable image"), (_truncated, "not a readable image"),
    (_zero_bytes, "empty file (0 bytes)")])
def test_query_broken_image(mini, tmp_path, damage, message):
    s, m = mini
    p = tmp_path / "q.png"
    shutil.copyfile(s.root / s.rgb[0], p)
    damage(p)
    assert_one_line_error(query(p, "--map", m), str(p), message)


def test_query_image_missing(mini, tmp_path):
    _, m = mini
    assert_one_line_error(query(tmp_path / "nope.png", "--map", m), "image not found")


def test_query_wrong_size(mini, tmp_path):
    s, m = mini
    p = write_png(tmp_path / "small.png", cv2.imread(str(s.root / s.rgb[0]))[:240, :320])
    assert_one_line_error(query(p, "--map", m), str(p), "320x240", "expects 640x480")


def test_query_depth_8bit(mini, tmp_path):
    s, m = mini
    d = write_png(tmp_path / "d8.png", np.full((480, 640), 9, np.uint8))
    assert_one_line_error(query(s.root / s.rgb[3], "--map", m, "--depth", d), str(d),
                          "expected 16-bit")


def test_query_depth_is_a_colour_image(mini):
    s, m = mini
    assert_one_line_error(query(s.root / s.rgb[3], "--map", m, "--depth", s.root / s.rgb[3]),
                          "3 channels, expected 1")


def test_query_depth_all_zero_leaves_distance_unavailable(mini, tmp_path):
    s, m = mini
    d = write_png(tmp_path / "d0.png", np.zeros((480, 640), np.uint16))
    r = query(s.root / s.rgb[3], "--map", m, "--depth", d, "--json")
    assert r.exit_code == 0, stderr_of(r)
    res = json.loads(r.stdout)
    assert res["status"] == "localized"
    assert res["distance_m"] is None and res["distance_centre_m"] is None


def test_query_several_images_one_broken(mini, tmp_path):
    s, m = mini
    bad = tmp_path / "bad.png"
    bad.write_text("nope")
    r = query(s.root / s.rgb[3], bad, "--map", m, "--json")
    assert r.exit_code == 0, stderr_of(r)
    assert f"reloc: error: {bad}: not a readable image" in stderr_of(r)
    lines = [json.loads(ln) for ln in r.stdout.splitlines()]
    assert [d["status"] for d in lines] == ["localized", "error"]


def test_query_folder_without_images(mini, tmp_path):
    _, m = mini
    (tmp_path / "empty").mkdir()
    assert_one_line_error(query(tmp_path / "empty", "--map", m), str(tmp_path / "empty"),
                          "folder holds no images")


def test_query_from_list_problems(mini, tmp_path):
    _, m = mini
    assert_one_line_error(query("--from-list", tmp_path / "nope.txt", "--map", m),
                          str(tmp_path / "nope.txt"), "No such file")
    assert_one_line_error(query("--from-list", tmp_path, "--map", m), "Is a directory")
    lst = tmp_path / "list.txt"
    lst.write_bytes(b"\xff\xfeimages\n")
    assert_one_line_error(query("--from-list", lst, "--map", m), str(lst), "not UTF-8")


def test_query_groundtruth_malformed(mini, tmp_path):
    s, m = mini
    gt = tmp_path / "gt.txt"
    gt.write_text("# header\n1305031103.0 1 2 3\n")
    assert_one_line_error(query(s.root / s.rgb[3], "--map", m, "--groundtruth", gt),
                          f"{gt}:2:", "expected 8 columns")
    assert_one_line_error(query(s.root / s.rgb[3], "--map", m, "--groundtruth",
                                tmp_path / "nope.txt"), "file not found")


# ------------------------------------------------------------------------------ camera


@pytest.mark.parametrize("text, message", [
    ("Camera.fy: 516.5\nCamera.cx: 318.6\nCamera.cy: 255.3\n", "missing Camera.fx"),
    ("%YAML:1.0\nCamera.fx: 517.3\nCamera.fy: five\nCamera.cx: 1\nCamera.cy: 1\n",
     "Camera.fy is not a number: 'five'"),
    ("Camera.fx: -517\nCamera.fy: 516\nCamera.cx: 1\nCamera.cy: 1\n", "focal lengths"),
    ("Camera.fx: 517\nCamera.fy: 516\nCamera.cx: 1\nCamera.cy: 1\nCamera.width: 64.5\n",
     "integers"),
])
def test_camera_yaml_bad(seq, out, tmp_path, text, message):
    yaml = tmp_path / "cam.yaml"
    yaml.write_text(text)
    line = assert_one_line_error(build(seq.root, out, "--camera", yaml), str(yaml), message)
    if "not a number" in message:
        assert f"{yaml}:3:" in line
    assert_no_map(out)


@pytest.mark.parametrize("text, where, message", [
    ('%YAML:1.0\nFile.version: "1.0"\nCamera.type: "KannalaBrandt8"\nCamera1.fx: 517.3\n',
     ":3: ", "Camera.type 'KannalaBrandt8' is not supported"),
    ("Camera.fx: 517.3\nCamera.fy: 516.5\n  Camera.cx: 318.6\n", ":3: ",
     "cannot parse: Incorrect indentation"),
    ("camera_matrix: !!opencv-matrix\n  rows: 3\n  cols: 3\n  dt: d\n"
     "  data: [517.3, 0, 318.6, 0, 516.5, 255.3, 0, 0, 1]\n"
     "distortion_coefficients: !!opencv-matrix\n  rows: 1\n  cols: 8\n  dt: d\n"
     "  data: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633, 0.1, 0, 0]\n", ":6: ",
     "distortion_coefficients has 1 non-zero coefficient(s) after the 5th"),
])
def test_camera_file_bad_formats(seq, out, tmp_path, text, where, message):
    yaml = tmp_path / "cam.yaml"
    yaml.write_text(text)
    assert_one_line_error(build(seq.root, out, "--camera", yaml), f"{yaml}{where}{message}")
    assert_no_map(out)


def test_camera_file_orb_slam3_builds_a_map(seq, out, tmp_path):
    from reloc.mapfile.mapdb import map_summary

    yaml = tmp_path / "orbslam3.yaml"
    yaml.write_text('%YAML:1.0\nFile.version: "1.0"\nCamera.type: "PinHole"\n'
                    "Camera1.fx: 517.3\nCamera1.fy: 516.5\nCamera1.cx: 318.6\nCamera1.cy: 255.3\n"
                    "Camera1.k1: 0.2624\nCamera1.k2: -0.9531\nCamera1.p1: -0.0054\n"
                    "Camera1.p2: 0.0026\nCamera1.k3: 1.1633\nCamera.width: 640\n"
                    "Camera.height: 480\nRGBD.DepthMapFactor: 5000.0\n")
    result = build(seq.root, out, "--camera", yaml, "--index", "none")
    assert result.exit_code == 0, stderr_of(result)
    cam = map_summary(out)["camera"]
    assert (cam["name"], cam["fx"], cam["cy"], cam["dist"][4]) == ("orbslam3", 517.3, 255.3, 1.1633)


def test_camera_yaml_not_utf8_and_unknown_names(seq, out, tmp_path):
    yaml = tmp_path / "cam.yaml"
    yaml.write_bytes(b"Camera.fx: 5\xff17\n")
    assert_one_line_error(build(seq.root, out, "--camera", yaml), str(yaml), "not UTF-8")
    assert_one_line_error(build(seq.root, out, "--camera", "fr9"), "unknown camera 'fr9'")
    assert_one_line_error(build(seq.root, out, "--camera", tmp_path / "nope.yaml"),
                          "camera file not found")
    assert_one_line_error(build(seq.root, out, "--camera", tmp_path), "is a folder")
    assert_no_map(out)


def test_query_camera_yaml_bad(mini, tmp_path):
    s, m = mini
    yaml = tmp_path / "cam.yaml"
    yaml.write_text("Camera.fx: 1\n")
    assert_one_line_error(query(s.root / s.rgb[0], "--map", m, "--camera", yaml),
                          "missing Camera.fy, Camera.cx, Camera.cy")


# --------------------------------------------------------------------------- map files


def _copy_map(src: Path, dst: Path, edit=None) -> Path:
    shutil.copyfile(src, dst)
    if edit is not None:
        with h5py.File(dst, "a") as h5:
            edit(h5)
    return dst


def _replace(h5, name, value):
    del h5[name]
    h5[name] = value


MAP_CASES = {
    "text": (None, "not an HDF5 map file"),
    "empty": (None, "empty file (0 bytes)"),
    "half": (None, "truncated map file"),
    "newer": (lambda h: h.attrs.__setitem__("format_version", 4),
              "format_version 4 is not supported; this reloc"),
    "older": (lambda h: h.attrs.__setitem__("format_version", 0),
              "format_version 0 is not supported"),
    "no_descriptors": (lambda h: h.__delitem__("features/descriptors"),
                       "dataset /features/descriptors is missing"),
    "no_poses": (lambda h: h.__delitem__("frames/t_world_cam"),
                 "dataset /frames/t_world_cam is missing"),
    "float_descriptors": (lambda h: _replace(h, "features/descriptors",
                                             h["features/descriptors"][()].astype(np.float32)),
                          "features/descriptors is", "float32, expected"),
    "short_descriptors": (lambda h: _replace(h, "features/descriptors",
                                             h["features/descriptors"][()][:, :16]),
                          "features/descriptors is", ", 16) uint8, expected"),
    "scalar_index": (lambda h: _replace(h, "frames/index", 7), "frames/index is ()"),
    "bad_orb": (lambda h: h.attrs.__setitem__("orb_config", '{"n_features": 1.5}'),
                "orb_config.n_features has the wrong type"),
    "bad_camera": (lambda h: h.attrs.__setitem__("camera", "[1, 2]"), "bad camera settings"),
    "no_attr": (lambda h: h.attrs.__delitem__("format_version"), "not a reloc map"),
    "nan_pose": (lambda h: _replace(h, "frames/t_world_cam",
                                    np.full(h["frames/t_world_cam"].shape, np.nan)),
                 "non-finite pose"),
}


def _zero_frames(h5):
    for name in ("index", "timestamp_s", "rgb", "depth", "t_world_cam", "recording"):
        data = h5[f"frames/{name}"][()]
        _replace(h5, f"frames/{name}", data[:0])
    _replace(h5, "frames/feature_offsets", np.zeros(1, np.int64))
    for name in list(h5["features"]):
        _replace(h5, f"features/{name}", h5[f"features/{name}"][()][:0])


MAP_CASES["zero_frames"] = (_zero_frames, "map has no frames")


def _unsealed(src: Path, dst: Path) -> Path:
    """The map without its integrity seal (as older reloc versions wrote them)."""
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        for k in a:
            a.copy(a[k], b, k)
    return dst


@pytest.mark.parametrize("case", sorted(MAP_CASES))
def test_bad_map_files(mini, tmp_path, case):
    s, m = mini
    edit, *messages = MAP_CASES[case]
    p = tmp_path / f"{case}.h5"
    if case == "text":
        p.write_text("not a map\n")
    elif case == "empty":
        p.write_bytes(b"")
    elif case == "half":
        p.write_bytes(m.read_bytes()[: m.stat().st_size // 2])
    else:
        # h5py edits in place and would break the seal: edit an unsealed copy
        _copy_map(_unsealed(m, tmp_path / "plain.h5"), p, edit)
    assert_one_line_error(run_cli("info", p), str(p), *messages)
    if case in ("half", "newer", "no_descriptors", "zero_frames"):
        assert_one_line_error(query(s.root / s.rgb[0], "--map", p), str(p), *messages)


def test_map_versions_message_says_what_is_supported(mini, tmp_path):
    _, m = mini
    p = _copy_map(_unsealed(m, tmp_path / "plain.h5"), tmp_path / "v9.h5",
                  lambda h: h.attrs.__setitem__("format_version", 9))
    line = assert_one_line_error(run_cli("info", p))
    assert "reads version(s) 1" in line and "(upgrade reloc)" in line


def test_damaged_byte_is_caught_by_the_seal(mini, tmp_path):
    _, m = mini
    data = bytearray(m.read_bytes())
    data[len(data) // 3] ^= 0xFF
    p = tmp_path / "flipped.h5"
    p.write_bytes(bytes(data))
    # a byte of the small parts: "checksum mismatch"; of a bulk dataset: "block N of
    # /features/NAME fails its checksum" (a small map is checked whole when opened)
    assert_one_line_error(run_cli("info", p), str(p), "map file is damaged")


def test_unsealed_maps_still_read(mini, tmp_path):
    _, m = mini
    r = run_cli("info", _unsealed(m, tmp_path / "plain.h5"), "--json")
    assert r.exit_code == 0, stderr_of(r)
    assert json.loads(r.stdout)["n_frames"] == 6


def test_map_path_problems(mini, tmp_path):
    s, m = mini
    assert_one_line_error(query(s.root / s.rgb[0], "--map", tmp_path / "nope.h5"),
                          "map file not found", "reloc build-map")
    assert_one_line_error(query(s.root / s.rgb[0], "--map", tmp_path), str(tmp_path),
                          "is a folder")


# ---------------------------------------------------------------------- output paths


def test_output_folder_missing(seq, tmp_path):
    out = tmp_path / "no" / "such" / "map.h5"
    r = run_cli("build-map", seq.root, "-o", out, "--jobs", "1", "-q")
    assert_one_line_error(r, str(tmp_path / "no" / "such"), "output folder does not exist")
    assert not (tmp_path / "no").exists()


def test_output_is_a_folder(seq, tmp_path):
    (tmp_path / "dir.h5").mkdir()
    for extra in ((), ("--overwrite",)):
        r = run_cli("build-map", seq.root, "-o", tmp_path / "dir.h5", "-q", *extra)
        assert_one_line_error(r, str(tmp_path / "dir.h5"), "is a folder")
    assert not any((tmp_path / "dir.h5").iterdir())


def test_output_parent_is_a_file(seq, tmp_path):
    (tmp_path / "file").write_text("x")
    r = run_cli("build-map", seq.root, "-o", tmp_path / "file" / "m.h5", "-q")
    assert_one_line_error(r, "output folder is not a folder")


def test_output_exists(mini, seq, tmp_path):
    _, m = mini
    target = tmp_path / "old.h5"
    shutil.copyfile(m, target)
    before = target.read_bytes()
    assert_one_line_error(build(seq.root, target), "map already exists", "--overwrite")
    assert target.read_bytes() == before
    other = tmp_path / "notes.txt"
    other.write_text("my notes")
    assert_one_line_error(build(seq.root, other, "--overwrite"), "is not a map file",
                          "refusing to replace it")
    assert other.read_text() == "my notes"
    r = build(seq.root, target, "--overwrite")
    assert r.exit_code == 0, stderr_of(r)
    assert target.read_bytes() != before


# ------------------------------------------------------------------ options (usage errors)


@pytest.mark.parametrize("extra, fragment", [
    (("--holdout-every", "0"), "'--holdout-every': 0 is not in the range"),
    (("--features", "-5"), "'--features': -5"),
    (("--features", "0"), "'--features': 0"),
    (("--holdout-every", "5", "--holdout-offset", "5"), "--holdout-offset"),
    (("--holdout-every", "5", "--holdout-offset", "9"), "not smaller than --holdout-every"),
    (("--holdout-offset", "2"), "needs --holdout-every"),
    (("--holdout-offset", "-1", "--holdout-every", "5"), "'--holdout-offset': -1"),
    (("--jobs", "0"), "'--jobs'"),
    (("--max-dt", "0"), "'--max-dt'"),
    (("--max-dt", "nan"), "'nan' is not a finite number"),
    (("--levels", "0"), "'--levels'"),
    (("--scale-factor", "1.0"), "'--scale-factor'"),
    (("--fast-threshold", "300"), "'--fast-threshold'"),
    (("--features", "many"), "'many' is not a valid integer"),
])
def test_build_map_options_fail_at_parse_time(seq, out, extra, fragment):
    assert_usage_error(build(seq.root, out, *extra), fragment)
    assert_no_map(out)


@pytest.mark.parametrize("extra, fragment", [
    (("--ratio", "0"), "'--ratio': 0.0 is not in the range"),
    (("--ratio", "1.5"), "'--ratio'"),
    (("--top-k", "0"), "'--top-k'"),
    (("--min-inliers", "3"), "'--min-inliers'"),
    (("--min-matches", "-1"), "'--min-matches'"),
    (("--min-match-ratio", "2"), "'--min-match-ratio'"),
    (("--ransac-px", "0"), "'--ransac-px'"),
    (("--retrieval", "magic"), "'--retrieval'"),
    (("--jobs", "0"), "'--jobs'"),
    (("--draw", "out.xyz"), "needs an image suffix"),
])
def test_query_options_fail_at_parse_time(mini, extra, fragment):
    s, m = mini
    assert_usage_error(run_cli("query", s.root / s.rgb[0], "--map", m, *extra), fragment)


def test_query_contradictions_fail_before_any_work(mini, tmp_path):
    s, m = mini
    img = s.root / s.rgb[0]
    missing_map = tmp_path / "nope.h5"  # usage errors come before the map is even opened
    assert_usage_error(run_cli("query", img, img, "--map", missing_map, "--depth", img),
                       "--depth and --draw take a single IMAGE")
    assert_usage_error(run_cli("query", s.root / "rgb", "--map", missing_map, "--draw",
                               tmp_path / "d.png"), "single IMAGE")
    assert_usage_error(run_cli("query", "--map", missing_map), "give at least one IMAGE")
    assert_usage_error(run_cli("query", img, "--map", m, "--draw", tmp_path),
                       "is a directory")
    assert_usage_error(run_cli("query", img), "Missing option '--map'")


def test_unknown_command_and_option():
    assert_usage_error(run_cli("bogus"), "No such command 'bogus'")
    assert_usage_error(run_cli("info", "--bogus"), "No such option")


def test_query_nan_options_fail_at_parse_time(mini):
    s, m = mini
    for opt in ("--ratio", "--ransac-px", "--min-match-ratio"):
        assert_usage_error(run_cli("query", s.root / s.rgb[0], "--map", m, opt, "nan"),
                           f"'{opt}'", "not a finite number")


# ------------------------------------------------------------------ out-of-scene rejection


def _every_nth_image(seq_dir: Path, n: int) -> list[Path]:
    rgb = sorted((seq_dir / "rgb").glob("*.png"))
    step = max(1, len(rgb) // n)
    return rgb[step // 2::step][:n]


@pytest.fixture(scope="module")
def junk_images(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("junk")
    rng = np.random.default_rng(7)
    return [
        write_png(d / "noise.png", rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)),
        write_png(d / "blurred_noise.png", cv2.GaussianBlur(
            rng.integers(0, 256, (480, 640), dtype=np.uint8), (0, 0), 1.5)),
        write_png(d / "white.png", np.full((480, 640, 3), 255, np.uint8)),
        write_png(d / "black.png", np.zeros((480, 640, 3), np.uint8)),
    ]


def _with_default_index(src: Path, dst: Path) -> Path:
    """The map, or a copy of it with the default retrieval index stored if it has none
    (building one at every query would take a while)."""
    from reloc.mapfile.mapdb import read_map, write_map
    from reloc.retrieval.index import DEFAULT_INDEX, build_index, get_num_threads, set_num_threads

    data = read_map(src)
    if data.index_kind == DEFAULT_INDEX and data.index_blob is not None:
        return src  # the session maps may already store one
    threads = get_num_threads()
    set_num_threads(1)  # OpenMP threads time-slice badly on a busy machine (5x slower)
    try:
        idx = build_index(DEFAULT_INDEX, data.features.descriptors)
    finally:
        set_num_threads(threads)
    data.index_blob, data.index_kind, data.index_params = idx.serialize(), idx.kind, idx.params
    return write_map(dst, data)


@pytest.mark.parametrize("map_name, other", [("fr1", "fr3"), ("fr3", "fr1")])
def test_out_of_scene_images_are_never_accepted(request, tmp_path, junk_images, map_name,
                                                other):
    """Images of the other sequence, noise and blank images: zero false accepts (default
    index retrieval, default thresholds)."""
    m = _with_default_index(request.getfixturevalue(f"{map_name}_map"), tmp_path / "m.h5")
    images = _every_nth_image(request.getfixturevalue(f"{other}_dir"), 5) + junk_images
    r = run_cli("query", *images, "--map", m, "--json")
    assert r.exit_code == 0, stderr_of(r)
    results = [json.loads(ln) for ln in r.stdout.splitlines()]
    assert [d["image"] for d in results] == [str(p) for p in images]
    accepted = [(d["image"], d["n_inliers"]) for d in results if d["status"] != "no_match"]
    assert accepted == []
    assert all(d["reason"] for d in results)
    assert "Traceback" not in stderr_of(r)


def test_unknown_retrieval_index_kind(mini, seq, out, tmp_path):
    s, m = mini

    def add_index(h5):
        if "index" in h5:  # maps store the default index; replace it
            del h5["index"]
        g = h5.create_group("index")
        g.create_dataset("blob", data=np.zeros(4, np.uint8))
        g.attrs["kind"] = "bogus"
        g.attrs["params"] = "{}"

    p = _copy_map(_unsealed(m, tmp_path / "plain.h5"), tmp_path / "idx.h5", add_index)
    assert_one_line_error(run_cli("query", s.root / s.rgb[0], "--map", p), str(p),
                          "retrieval index is of unknown kind 'bogus'", "--retrieval exact")
    r = query(s.root / s.rgb[0], "--map", p, "--json")  # exact retrieval ignores the index
    assert r.exit_code == 0, stderr_of(r)
    assert_usage_error(build(seq.root, out, "--index", "bogus"), "'--index'", "'bogus'")
    assert_no_map(out)
