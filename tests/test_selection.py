"""build-map --range / --stride: which frames are mapped and which are held out."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_usage_error, run_cli

from reloc.build.builder import FrameSelection, parse_range
from reloc.io.tum import Frame, load_sequence
from reloc.mapfile.mapdb import read_map


def _frames(n=20, dt=0.1):
    return [Frame(i, 100.0 + i * dt, f"rgb/{i}.png", f"d/{i}.png", 100.0 + i * dt,
                  np.r_[0, 0, 0, 0, 0, 0, 1.0]) for i in range(n)]


def test_range_and_stride_by_hand():
    fr = _frames()
    # seconds from the first frame, end exclusive: 0.5 <= t < 1.2 -> frames 5..11
    roles = FrameSelection(range_s=(0.5, 1.2)).mapped_roles(fr)
    assert [i for i, r in enumerate(roles) if r] == [5, 6, 7, 8, 9, 10, 11]
    # every 3rd of those, counted from the first in range
    roles = FrameSelection(range_s=(0.5, None), stride=3).mapped_roles(fr)
    assert [i for i, r in enumerate(roles) if r] == [5, 8, 11, 14, 17]
    roles = FrameSelection(range_s=(None, 0.75), stride=2, holdout_every=4).mapped_roles(fr)
    assert [i for i, r in enumerate(roles) if r] == [2, 6]
    assert FrameSelection().is_default and not FrameSelection(stride=2).is_default


def test_stride_counts_only_frames_that_can_be_mapped():
    # frames 0-2 have no pose (ground truth starts later) and 7 no depth: with a stride
    # they cost no keyframe, so the map starts at the first usable frame
    fr = _frames()
    usable = [i not in (0, 1, 2, 7) for i in range(len(fr))]
    roles = FrameSelection(stride=4).mapped_roles(fr, usable)
    assert [i for i, r in enumerate(roles) if r] == [3, 8, 12, 16]
    # without a stride every frame in range is taken, to be reported as skipped if unusable
    roles = FrameSelection(range_s=(None, 0.5)).mapped_roles(fr, usable)
    assert [i for i, r in enumerate(roles) if r] == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("text,expect", [("0:15", (0.0, 15.0)), (":15", (None, 15.0)),
                                         ("2.5:", (2.5, None)), (" 1 : 2 ", (1.0, 2.0))])
def test_parse_range(text, expect):
    assert parse_range(text) == expect


@pytest.mark.parametrize("text", ["15", "5:2", "a:3", "1:2:3", "nan:4", "3:3"])
def test_parse_range_rejects(text):
    with pytest.raises(ValueError):
        parse_range(text)


def test_cli_maps_the_range_and_holds_out_the_rest(tmp_path, fr3_dir):
    out = tmp_path / "m.h5"
    res = run_cli("build-map", fr3_dir, "-o", out, "--range", ":3", "--stride", "2", "-q",
                  "--index", "none")
    assert res.exit_code == 0, res.output
    data = read_map(out)
    seq = load_sequence(fr3_dir)
    t0 = seq.frames[0].timestamp_s
    in_range = [f for f in seq.frames if f.timestamp_s - t0 < 3.0]
    expect = [f.index for f in in_range if f.depth and f.t_world_cam is not None][::2]
    assert data.frames.index.tolist() == expect
    # the other frames are held out: reloc evaluate queries them
    assert len(data.frames) + len(data.heldout) + sum(data.build["skipped"].values()) == \
        len(seq.frames)
    assert data.build["selection"]["range_s"] == [None, 3.0]


@pytest.mark.parametrize("args,fragment", [(["--range", "5:2"], "--range"),
                                           (["--range", "x"], "--range"),
                                           (["--stride", "0"], "--stride")])
def test_cli_bad_selection(tmp_path, fr3_dir, args, fragment):
    res = run_cli("build-map", fr3_dir, "-o", tmp_path / "m.h5", *args)
    assert_usage_error(res, fragment)
    assert not (tmp_path / "m.h5").exists()


def test_cli_range_outside_the_recording(tmp_path, fr3_dir):
    res = run_cli("build-map", fr3_dir, "-o", tmp_path / "m.h5", "--range", "100:200")
    assert res.exit_code == 2 and "--range" in res.stderr
    assert not (tmp_path / "m.h5").exists()
