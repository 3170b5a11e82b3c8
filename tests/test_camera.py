"""Camera presets, camera files (ORB-SLAM2, ORB-SLAM3, OpenCV), undistortion."""

import cv2
import numpy as np
import pytest

from reloc.core.camera import PRESETS, load_camera_yaml, parse_camera_yaml, resolve_camera
from reloc.core.errors import CameraError, FormatError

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


# ------------------------------------------------------------------- camera file formats
# TUM's published fr1 calibration, written in each layout reloc reads.

FR1 = PRESETS["fr1"]

ORB_SLAM2_FR1 = """%YAML:1.0
Camera.fx: 517.3
Camera.fy: 516.5
Camera.cx: 318.6
Camera.cy: 255.3
Camera.k1: 0.2624
Camera.k2: -0.9531
Camera.p1: -0.0054
Camera.p2: 0.0026
Camera.k3: 1.1633
Camera.width: 640
Camera.height: 480
Camera.bf: 40.0
ORBextractor.nFeatures: 1000
DepthMapFactor: 5000.0
"""

ORB_SLAM3_FR1 = """%YAML:1.0

#--------------------------------------------------------------------------------------------
# Camera Parameters. Adjust them!
#--------------------------------------------------------------------------------------------
File.version: "1.0"

Camera.type: "PinHole"

# Camera calibration and distortion parameters (OpenCV)
Camera1.fx: 517.3
Camera1.fy: 516.5
Camera1.cx: 318.6
Camera1.cy: 255.3

Camera1.k1: 0.2624
Camera1.k2: -0.9531
Camera1.p1: -0.0054
Camera1.p2: 0.0026
Camera1.k3: 1.1633

Camera.width: 640
Camera.height: 480
Camera.fps: 30
Camera.RGB: 1

Stereo.ThDepth: 40.0
Stereo.b: 0.07732

# Depth map values factor
RGBD.DepthMapFactor: 5000.0

IMU.T_b_c1: !!opencv-matrix
   rows: 4
   cols: 4
   dt: f
   data: [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
"""

OPENCV_FR1 = """%YAML:1.0
---
calibration_time: "Thu 01 Jan 2026"
image_width: 640
image_height: 480
flags: 0
fisheye_model: 0
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 517.3, 0., 318.6, 0., 516.5, 255.3, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.2624, -0.9531, -0.0054, 0.0026, 1.1633 ]
avg_reprojection_error: 0.21
"""

# ROS camera_info YAML: no %YAML header, untagged {rows, cols, data} matrices
ROS_FR1 = """image_width: 640
image_height: 480
camera_name: kinect_rgb
camera_matrix:
  rows: 3
  cols: 3
  data: [517.3, 0, 318.6, 0, 516.5, 255.3, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
"""


def assert_fr1(cam, dist=FR1.dist, size=(640, 480), depth_scale=5000.0):
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (517.3, 516.5, 318.6, 255.3)
    assert cam.dist == pytest.approx(dist, abs=1e-12)
    assert (cam.width, cam.height, cam.depth_scale) == (*size, depth_scale)


def _opencv_written(fmt: str, dist: np.ndarray) -> str:
    """What OpenCV itself writes for the fr1 calibration (YAML, XML or JSON)."""
    fs = cv2.FileStorage(f"calib.{fmt}", cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", FR1.K)
    fs.write("distortion_coefficients", dist)
    return fs.releaseAndGetString()


@pytest.mark.parametrize("text", [ORB_SLAM2_FR1, ORB_SLAM3_FR1, OPENCV_FR1, ROS_FR1],
                         ids=["orb-slam2", "orb-slam3", "opencv", "ros-camera-info"])
def test_camera_file_layouts_give_the_fr1_camera(text):
    assert_fr1(parse_camera_yaml(text, "fr1.yaml"))
    # the %YAML header is optional
    body = "\n".join(ln for ln in text.splitlines() if not ln.startswith("%YAML"))
    assert_fr1(parse_camera_yaml(body, "fr1.yaml"))


@pytest.mark.parametrize("fmt", ["yaml", "xml", "json"])
def test_files_written_by_opencv_are_read(fmt):
    # cv2.FileStorage writes a column vector of 5 and full double precision
    text = _opencv_written(fmt, FR1.dist_coeffs.reshape(5, 1))
    assert_fr1(parse_camera_yaml(text, f"calib.{fmt}"))


def test_opencv_distortion_sizes():
    four = _opencv_written("yaml", FR1.dist_coeffs[:4].reshape(1, 4))
    assert_fr1(parse_camera_yaml(four), dist=(*FR1.dist[:4], 0.0))
    # 8 coefficients (rational model) with k4 = k5 = k6 = 0 are the 5-parameter model
    eight = _opencv_written("yaml", np.r_[FR1.dist_coeffs, 0, 0, 0].reshape(1, 8))
    assert_fr1(parse_camera_yaml(eight))
    no_dist = OPENCV_FR1.split("distortion_coefficients")[0]
    assert_fr1(parse_camera_yaml(no_dist), dist=(0.0,) * 5)


def test_orb_slam_defaults_and_variants():
    minimal = "Camera.fx: 517.3\nCamera.fy: 516.5\nCamera.cx: 318.6\nCamera.cy: 255.3\n"
    assert_fr1(parse_camera_yaml(minimal), dist=(0.0,) * 5)
    # ORB-SLAM3 "Rectified": an ideal pinhole (no distortion keys at all)
    rectified = "\n".join(ln for ln in ORB_SLAM3_FR1.splitlines()
                          if not ln.startswith(("Camera1.k", "Camera1.p")))
    rectified = rectified.replace('"PinHole"', '"Rectified"')
    assert_fr1(parse_camera_yaml(rectified), dist=(0.0,) * 5)
    # ORB-SLAM3 without k3 (4 coefficients), and another depth factor and size
    no_k3 = (ORB_SLAM3_FR1.replace("Camera1.k3: 1.1633\n", "")
             .replace("RGBD.DepthMapFactor: 5000.0", "RGBD.DepthMapFactor: 1000.0")
             .replace("Camera.width: 640", "Camera.width: 320"))
    assert_fr1(parse_camera_yaml(no_k3), dist=(*FR1.dist[:4], 0.0), size=(320, 480),
               depth_scale=1000.0)
    # a quoted number is still a number (as before FileStorage)
    assert parse_camera_yaml(minimal.replace("517.3", '"517.3"')).fx == 517.3


def test_camera_file_in_sequence_folder(tmp_path):
    seq = tmp_path / "my_sequence"
    seq.mkdir()
    (seq / "camera.yaml").write_text(ORB_SLAM3_FR1)
    cam = resolve_camera(None, seq)
    assert_fr1(cam)
    assert cam.name == "camera"


def _error(text: str, cls=FormatError) -> str:
    with pytest.raises(cls) as info:
        parse_camera_yaml(text, "cam.yaml")
    message = str(info.value)
    assert "\n" not in message and message.startswith("cam.yaml")
    return message


@pytest.mark.parametrize("text, cls, expected", [
    (ORB_SLAM3_FR1.replace('"PinHole"', '"KannalaBrandt8"'), CameraError,
     "cam.yaml:8: Camera.type 'KannalaBrandt8' is not supported"),
    (ORB_SLAM3_FR1.replace('"PinHole"', '"Rectified"'), CameraError,
     "cam.yaml:16: Camera1.k1 is given for a Camera.type \"Rectified\" camera"),
    (ORB_SLAM3_FR1.replace('"PinHole"', '"pinhole"'), CameraError,
     "Camera.type 'pinhole' is not supported"),
    (ORB_SLAM3_FR1.replace("Camera.type: \"PinHole\"", "Camera.type: 3"), FormatError,
     "cam.yaml:8: Camera.type must be a string, not a number"),
    (ORB_SLAM3_FR1.replace("Camera1.cx: 318.6\n", ""), FormatError, "cam.yaml: missing Camera1.cx"),
    (ORB_SLAM3_FR1.replace("Camera1.k2", "Camera.k2"), FormatError,
     "cam.yaml:17: Camera.k2 (ORB-SLAM2) in a file with ORB-SLAM3 Camera1.* keys"),
    (ORB_SLAM3_FR1 + "Camera.newWidth: 320\n", CameraError,
     "Camera.newWidth: resizing the images is not supported"),
    (ORB_SLAM3_FR1 + "DepthMapFactor: 5000.0\n", FormatError,
     "both DepthMapFactor (ORB-SLAM2) and RGBD.DepthMapFactor (ORB-SLAM3) are given"),
    (ORB_SLAM2_FR1 + "Camera.fx: 520.0\n", FormatError,
     "cam.yaml:16: Camera.fx is given more than once (lines 2, 16)"),
    (ORB_SLAM2_FR1.replace("1.1633", ".nan"), FormatError, "cam.yaml:10: Camera.k3 is not finite"),
    (ORB_SLAM2_FR1.replace("516.5", "[516.5]"), FormatError,
     "cam.yaml:3: Camera.fy is not a number but a list"),
    (ORB_SLAM2_FR1.replace("Camera.height: 480", "Camera.height: 480.5"), FormatError,
     "cam.yaml:12: Camera.width/height must be integers: Camera.height is 480.5"),
    ("- 517.3\n- 516.5\n", FormatError, "expected 'key: value' pairs at the top level"),
])
def test_orb_slam_file_errors(text, cls, expected):
    assert expected in _error(text, cls)


@pytest.mark.parametrize("text, cls, expected", [
    (OPENCV_FR1.replace("1.1633 ]", "1.1633, 0.01, 0., 0. ]").replace("cols: 5", "cols: 8"),
     CameraError, "cam.yaml:13: distortion_coefficients has 1 non-zero coefficient(s) after "
     "the 5th (of 8)"),
    (OPENCV_FR1.replace("1.1633 ]", "1.1633, 0. ]").replace("cols: 5", "cols: 6"),
     FormatError, "cam.yaml:13: distortion_coefficients is 1x6; expected 1xN or Nx1"),
    (OPENCV_FR1.replace("cols: 5", "cols: 4"), FormatError,
     "cam.yaml:13: distortion_coefficients: 5 data values for a 1x4 matrix"),
    (OPENCV_FR1.replace("318.6", "cx"), FormatError,
     "cam.yaml:8: camera_matrix: data[2] is not a number: 'cx'"),
    (OPENCV_FR1.replace("[ 517.3, 0.,", "[ 517.3, 0.5,"), CameraError,
     "cam.yaml:8: camera_matrix has skew 0.5"),
    (OPENCV_FR1.replace("0., 0., 1. ]", "0., 0., 2. ]"), FormatError,
     "camera_matrix is not an intrinsic matrix"),
    (OPENCV_FR1.replace("rows: 3", "rows: 1").replace(
        "517.3, 0., 318.6, 0., 516.5, 255.3, 0., 0., 1.", "517.3, 0., 318.6"), FormatError,
     "camera_matrix is 1x3, expected 3x3"),
    (OPENCV_FR1.replace("fisheye_model: 0", "fisheye_model: 1"), CameraError,
     "cam.yaml:7: fisheye_model is set: the fisheye model is not supported"),
    (ROS_FR1.replace("plumb_bob", "equidistant"), CameraError,
     "cam.yaml:8: distortion_model 'equidistant' is not supported"),
    (OPENCV_FR1.split("camera_matrix")[0] + "camera_matrix: 517.3\n", FormatError,
     "cam.yaml:8: camera_matrix must be an !!opencv-matrix with rows, cols and data, "
     "not a number"),
    (OPENCV_FR1 + "Camera.fx: 517.3\n", FormatError,
     "Camera.fx (ORB-SLAM) in a file with an OpenCV camera_matrix"),
    (OPENCV_FR1.split("camera_matrix")[0] + OPENCV_FR1.split("   data: [ 517.3, 0., 318.6, "
     "0., 516.5, 255.3, 0., 0., 1. ]\n")[1], FormatError, "cam.yaml: missing camera_matrix"),
])
def test_opencv_file_errors(text, cls, expected):
    assert expected in _error(text, cls)


@pytest.mark.parametrize("text, expected", [
    ("Camera.fx: 517.3\n  Camera.fy: [516.5\n", "cam.yaml:2: cannot parse: "),
    ("Camera.fx: 517.3\nCamera.fy: 516.5\n\tCamera.cx: 318.6\n", "cam.yaml:3: cannot parse: "
     "Tabs are prohibited"),
    ("%YAML:1.0\nCamera.fx: 517.3\nCamera.fy: [516.5, 1\n", "cam.yaml:3: cannot parse: Missing , "),
])
def test_syntax_errors_name_the_line_on_one_line(text, expected, capfd):
    assert expected in _error(text)
    assert capfd.readouterr() == ("", "")  # nothing printed by OpenCV or reloc


@pytest.mark.parametrize("cv_message", [
    # OpenCV 5 puts "(line): what" where OpenCV 4 puts the function name, and vice versa
    "OpenCV(5.1.0) /io/opencv/modules/core/src/persistence_yml.cpp:794: error: "
    "(-212:Parsing error) parseValue in function '(4): Incorrect indentation'\n",
    "OpenCV(4.8.0) /io/opencv/modules/core/src/persistence.cpp:717: error: "
    "(-212:Parsing error) cam.yaml(4): Incorrect indentation in function 'parseValue'\n",
])
def test_opencv_parse_error_messages_of_both_versions(monkeypatch, cv_message):
    def fail(*args):
        raise cv2.error(cv_message)

    monkeypatch.setattr(cv2, "FileStorage", fail)
    # the %YAML header reloc puts in front moves FileStorage's line 4 to the file's line 3
    assert _error("Camera.fx: 1\n") == ("cam.yaml:3: cannot parse: Incorrect indentation "
                                        "(expected an OpenCV FileStorage file: YAML, or "
                                        "OpenCV's XML or JSON)")
    assert _error("%YAML:1.0\nCamera.fx: 1\n").startswith("cam.yaml:4: cannot parse: Incorrect")
