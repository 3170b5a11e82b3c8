"""Camera presets, YAML loading, undistortion."""

import numpy as np
import pytest

from reloc.camera import PRESETS, load_camera_yaml, parse_camera_yaml, resolve_camera
from reloc.errors import CameraError, FormatError

YAML = """%YAML:1.0
Camera.fx: 517.306408
Camera.fy: 516.469215
Camera.cx: 318.643040
Camera.cy: 255.313989
Camera.k1: 0.262383
Camera.k2: -0.953104
Camera.p1: -0.005358
Camera.p2: 0.002628
Camera.k3: 1.163314
Camera.width: 640
Camera.height: 480
Camera.fps: 30.0   # ignored
DepthMapFactor: 5000.0
"""


def test_presets_have_tum_intrinsics():
    assert PRESETS["fr1"].fx == 517.3 and PRESETS["fr1"].dist[4] == 1.1633
    assert PRESETS["fr2"].cy == 249.7 and PRESETS["fr2"].dist[0] == 0.2312
    assert PRESETS["fr3"].fx == 535.4 and not PRESETS["fr3"].is_distorted
    np.testing.assert_allclose(PRESETS["fr3"].K, [[535.4, 0, 320.1], [0, 539.2, 247.6], [0, 0, 1]])


def test_yaml_loading(tmp_path):
    cam = parse_camera_yaml(YAML)
    assert cam.fx == pytest.approx(517.306408) and cam.dist[2] == pytest.approx(-0.005358)
    assert (cam.width, cam.height, cam.depth_scale) == (640, 480, 5000.0)
    path = tmp_path / "cam.yaml"
    path.write_text(YAML)
    assert load_camera_yaml(path).dist[0] == pytest.approx(0.262383)
    assert resolve_camera(str(path)).fx == pytest.approx(517.306408)


def test_yaml_errors_name_the_line():
    with pytest.raises(FormatError, match=r":3: Camera.cx is not a number"):
        parse_camera_yaml("Camera.fx: 1\nCamera.fy: 1\nCamera.cx: abc\nCamera.cy: 1\n", "c.yaml")
    with pytest.raises(FormatError, match="missing Camera.fy"):
        parse_camera_yaml("Camera.fx: 1\nCamera.cx: 1\nCamera.cy: 1\n")
    with pytest.raises(FormatError, match="must be > 0"):
        parse_camera_yaml("Camera.fx: -1\nCamera.fy: 1\nCamera.cx: 1\nCamera.cy: 1\n")


def test_resolve_from_folder_name(tmp_path):
    for n in (1, 2, 3):
        d = tmp_path / f"rgbd_dataset_freiburg{n}_desk"
        d.mkdir()
        assert resolve_camera(None, d).name == f"fr{n}"
    with pytest.raises(CameraError, match="--camera"):
        resolve_camera(None, tmp_path)
    with pytest.raises(CameraError, match="unknown camera"):
        resolve_camera("fr9")


def test_undistort_distort_round_trip_fr1():
    cam = PRESETS["fr1"]
    xs, ys = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    raw = np.stack([xs.ravel(), ys.ravel()], axis=1)
    undist = cam.undistort_points(raw)
    assert np.abs(cam.distort_points(undist) - raw).max() < 0.01
    # fr1 distortion is large in the corners: undistortion must actually move them
    assert np.abs(undist - raw).max() > 5.0
    # the principal point does not move
    np.testing.assert_allclose(cam.undistort_points([[cam.cx, cam.cy]]), [[cam.cx, cam.cy]],
                               atol=1e-6)


def test_backproject_project_round_trip():
    cam = PRESETS["fr2"]
    px = np.array([[10.0, 20.0], [320.0, 240.0], [600.5, 470.25]])
    z = np.array([0.5, 1.0, 4.0])
    pts = cam.backproject(px, z)
    np.testing.assert_allclose(pts[:, 2], z)
    np.testing.assert_allclose(cam.project(pts), px, atol=1e-9)
