"""The grid ORB detector against OpenCV's, on real TUM frames and a blurred copy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from reloc.features.orb import OrbConfig, _ic_angles, extract, level_shares
from reloc.io.images import read_gray


@pytest.fixture(scope="module")
def images(fr1_dir, fr3_dir):
    paths = sorted((fr1_dir / "rgb").glob("*.png"))[::60] + sorted((fr3_dir / "rgb").glob(
        "*.png"))[::30]
    return [read_gray(p) for p in paths]


def _cells_covered(kp: np.ndarray, nx=16, ny=12) -> int:
    cx = np.minimum((kp[:, 0] / 640 * nx).astype(int), nx - 1)
    cy = np.minimum((kp[:, 1] / 480 * ny).astype(int), ny - 1)
    return len(np.unique(cy * nx + cx))


def test_grid_keeps_n_features_spread_over_the_image(images):
    grid, ocv = OrbConfig(detector="grid"), OrbConfig(detector="opencv")
    for img in images:
        kg, dg = extract(img, grid)
        ko, _ = extract(img, ocv)
        assert len(kg) == grid.n_features == len(dg)
        assert _cells_covered(kg) >= _cells_covered(ko)
        counts = np.bincount(kg[:, 4].astype(int), minlength=grid.n_levels)
        assert (counts <= level_shares(grid)).all()
        # inside the image, away from the border where the descriptor patch would not fit
        assert kg[:, 0].min() >= 31 and kg[:, 0].max() < 640 - 31
        assert kg[:, 1].min() >= 31 and kg[:, 1].max() < 480 - 31


def test_grid_falls_back_to_the_weak_threshold_on_blur(images):
    blurred = cv2.GaussianBlur(images[0], (0, 0), 3.0)
    kg, _ = extract(blurred, OrbConfig(detector="grid"))
    ko, _ = extract(blurred, OrbConfig(detector="opencv"))
    assert len(kg) == 1000 and len(ko) < 800
    # without the fallback (weak threshold = strong threshold) it finds far fewer
    kn, _ = extract(blurred, OrbConfig(detector="grid", min_fast_threshold=20))
    assert len(kn) < len(kg)


def test_level_shares_are_geometric_and_sum_up():
    for cfg in (OrbConfig(), OrbConfig(n_features=2000, n_levels=4, scale_factor=1.5)):
        s = level_shares(cfg)
        assert s.sum() == cfg.n_features and len(s) == cfg.n_levels
        np.testing.assert_allclose(s[1:-1] / s[:-2], 1 / cfg.scale_factor, rtol=0.05)


def test_orientation_is_opencvs(images):
    kps = cv2.ORB_create(500, nlevels=1).detect(images[1], None)
    pts = np.array([k.pt for k in kps], np.float32)
    diff = (_ic_angles(images[1], pts, 15) - np.array([k.angle for k in kps]) + 180) % 360 - 180
    assert np.abs(diff).max() < 0.05


def test_configs_of_old_maps_keep_opencvs_detector():
    old = {"n_features": 1000, "scale_factor": 1.2, "n_levels": 8, "edge_threshold": 31,
           "first_level": 0, "wta_k": 2, "score_type": "harris", "patch_size": 31,
           "fast_threshold": 20}
    assert OrbConfig.from_dict(old).detector == "opencv"
    assert OrbConfig().detector == "grid"
    cfg = OrbConfig(min_fast_threshold=5)
    assert OrbConfig.from_dict(cfg.to_dict()) == cfg
    assert cfg.name == "orb-n1000-l8-grid"
    with pytest.raises(ValueError):
        OrbConfig(detector="sift")
    with pytest.raises(ValueError):
        OrbConfig(min_fast_threshold=30)


def test_two_threads_extract_the_same_features(images):
    """threads=2 (fine and coarse pyramid levels side by side) changes nothing, and the
    keypoint array built from the detector's own arrays equals OpenCV's KeyPoint list."""
    import reloc.features.orb as F

    cfg = OrbConfig()
    for img in images:
        k1, d1 = extract(img, cfg, threads=1)
        k2, d2 = extract(img, cfg, threads=2)
        assert len(k1) == 1000
        assert np.array_equal(k1, k2) and np.array_equal(d1, d2)
        kps, _ = F._grid_keypoints(img, cfg)
        out, desc = cfg.create().compute(img, kps)
        assert np.array_equal(F._keypoint_array(out), k1) and np.array_equal(desc, d1)


def test_overlapped_then_sees_every_row_once_in_order(images, monkeypatch):
    """extract_overlapped runs ``then`` on chunks of the fine levels (published level by
    level, taken by both threads) and on the coarse half: the results, in order, cover
    every row once, as one call over all rows would; from a pool thread (where
    ``background`` runs inline) it finishes too."""
    import reloc.features.orb as F
    from reloc.core.workers import background

    monkeypatch.setattr(F, "THEN_CHUNK", 16)
    cfg = OrbConfig()
    def then(desc):
        return desc.astype(np.int64).sum(axis=1)

    k1, d1 = extract(images[0], cfg, threads=1)
    for run in (lambda: F.extract_overlapped(images[0], cfg, then),
                lambda: background(F.extract_overlapped, images[0], cfg, then).result(60)):
        kps, desc, n_fine, out = run()
        assert np.array_equal(kps, k1) and np.array_equal(desc, d1)
        per_level = np.bincount(kps[:n_fine, 4].astype(int))  # chunks never span levels
        assert 0 < n_fine < len(kps) and len(per_level) == F.FINE_LEVELS
        assert len(out) == sum(-(-n // 16) for n in per_level) + 1
        assert np.array_equal(np.concatenate(out), d1.astype(np.int64).sum(axis=1))


def test_compiled_corners_equal_their_numpy_twins(images, kernel_mode):
    """The numba FAST scores are OpenCV's own (``KeyPoint.response``), and the grid
    extraction with the kernels (scores, spread, orientation moments) gives the very
    keypoints and descriptors of its numpy twin, on real frames, a blurred one (where
    the weak threshold takes over) and another config."""
    import reloc.features.orb as F
    from reloc.core import kernels

    assert kernels.enabled(), "numba is part of the test extra"
    for img in images[:3]:
        for threshold in (20, 7):
            inner = img[28:-28, 28:-28]  # a view, as the detector passes it
            kps = cv2.FastFeatureDetector_create(threshold, True).detect(inner, None)
            pts = np.asarray(cv2.KeyPoint_convert(kps), np.float32)
            assert len(kps) > 100
            assert np.array_equal(kernels.fast_scores(inner, pts),
                                  np.array([k.response for k in kps], np.float32))
    blurred = cv2.GaussianBlur(images[0], (0, 0), 3.0)
    for cfg in (OrbConfig(), OrbConfig(n_features=2000, min_fast_threshold=5)):
        for img in [*images, blurred]:
            out = {}
            for mode in ("numba", "numpy"):
                kernel_mode(mode)
                out[mode] = F.extract(img, cfg)
            assert len(out["numba"][0]) > 0.9 * cfg.n_features
            for a, b in zip(out["numba"], out["numpy"], strict=True):
                assert np.array_equal(a, b)


def test_levels_described_alone_give_opencvs_descriptors(images):
    """Each level described on its own (``_DescriptorPyramid``, as the two threads do)
    gives the descriptors of one ``cv2.ORB.compute`` over all levels."""
    import reloc.features.orb as F

    cfg = OrbConfig()
    for img in images:
        kps, arr = F._grid_keypoints(img, cfg)
        _, ref = cfg.create().compute(img, kps)
        k1, d1 = F._grid_features(img, cfg, range(cfg.n_levels))
        assert np.array_equal(k1, arr) and np.array_equal(d1, ref)
        assert len(np.unique(arr[:, 4])) == cfg.n_levels
