"""The Python API of README's "Python" section: build a map, localize an image, read the
pose, evaluate -- on the shared fr3_teddy frames, checked against ground truth."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import reloc
from reloc.io.images import read_gray
from reloc.io.tum import load_sequence


@pytest.fixture(scope="module")
def fr3_api_map(tmp_path_factory, fr3_dir):
    out = tmp_path_factory.mktemp("api") / "fr3.h5"
    report = reloc.build_map(fr3_dir, out, holdout_every=5, jobs=2)
    assert isinstance(report, reloc.BuildReport) and report.n_heldout == 20
    return out


def test_readme_script(fr3_api_map, fr3_dir):
    seq = load_sequence(fr3_dir)
    query = next(f for f in seq.frames if f.index % 5 == 0 and f.t_world_cam is not None)
    localizer = reloc.load_localizer(fr3_api_map)
    result = reloc.localize_image(fr3_dir / query.rgb, localizer)
    assert result.status == "localized"
    err = np.linalg.norm(result.t_world_cam[:3] - query.t_world_cam[:3])
    assert err < 0.05
    # an array works as well as a path (and gives the same pose)
    again = reloc.localize_image(read_gray(fr3_dir / query.rgb), localizer)
    np.testing.assert_allclose(again.t_world_cam, result.t_world_cam, atol=1e-9)
    assert result.timestamp_s == pytest.approx(query.timestamp_s)


def test_evaluate_in_threads_equals_one_thread(fr3_api_map, fr3_dir):
    config = reloc.LocalizeConfig(retrieval="index")
    loc = reloc.load_localizer(fr3_api_map, config)
    one = reloc.evaluate(fr3_dir, loc)
    two = reloc.evaluate(fr3_dir, loc, jobs=2)
    assert one.summary["n_queries"] == two.summary["n_queries"] >= 19
    assert one.summary["n_localized"] >= 0.95 * one.summary["n_queries"]
    for a, b in zip(one.queries, two.queries, strict=True):
        assert a.rgb == b.rgb and a.localized == b.localized
        if a.localized:
            np.testing.assert_allclose(a.est_t_world_cam, b.est_t_world_cam, atol=1e-9)


def test_import_reloc_is_light():
    out = subprocess.run(
        [sys.executable, "-c", "import sys, reloc; print(sorted({m.split('.')[0] for m in "
         "sys.modules} & {'cv2', 'faiss', 'h5py', 'scipy', 'numpy'}))"],
        capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"
    assert {"build_map", "load_localizer", "localize_image", "evaluate", "LocalizeConfig",
            "OrbConfig", "Localizer"} <= set(dir(reloc))
    with pytest.raises(AttributeError):
        _ = reloc.no_such_thing
