"""Shared fixtures: the real TUM data in ../shared/data and maps built from it once per run.

The data folder is ``$RELOC_SHARED_DATA`` or ``<repo>/../shared/data``. Without it a
test that needs it is skipped locally and FAILS under CI (``CI=true``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FR1 = "tum/rgbd_dataset_freiburg1_xyz"
FR3 = "tum/rgbd_dataset_freiburg3_teddy"
HOLDOUT_EVERY = 5


def shared_data_dir() -> Path:
    return Path(os.environ.get("RELOC_SHARED_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture
def kernel_mode():
    """``kernel_mode("numpy")`` turns the compiled kernels off in this test, any other
    mode on (``reloc.core.kernels.use``); as the environment says again after it."""
    from reloc.core import kernels

    yield lambda mode: kernels.use(mode != "numpy")
    kernels.use(None)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = shared_data_dir()
    if not (root / FR1 / "rgb.txt").is_file() or not (root / FR3 / "rgb.txt").is_file():
        msg = f"shared TUM data not found at {root} (set RELOC_SHARED_DATA)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    return root


@pytest.fixture(scope="session")
def fr1_dir(shared_data: Path) -> Path:
    return shared_data / FR1


@pytest.fixture(scope="session")
def fr3_dir(shared_data: Path) -> Path:
    return shared_data / FR3


def _build(tmp_factory, seq: Path, name: str) -> Path:
    from reloc.build.builder import build_map
    from reloc.retrieval.index import DEFAULT_INDEX

    out = tmp_factory.mktemp("maps") / f"{name}.h5"
    build_map(seq, out, holdout_every=HOLDOUT_EVERY, holdout_offset=0, jobs=2,
              index=DEFAULT_INDEX)
    return out


@pytest.fixture(scope="session")
def fr1_map(tmp_path_factory, fr1_dir: Path) -> Path:
    """Map of fr1_xyz with every 5th frame (index % 5 == 0) held out."""
    return _build(tmp_path_factory, fr1_dir, "fr1")


@pytest.fixture(scope="session")
def fr3_map(tmp_path_factory, fr3_dir: Path) -> Path:
    """Map of fr3_teddy with every 5th frame held out."""
    return _build(tmp_path_factory, fr3_dir, "fr3")


@pytest.fixture(scope="session")
def synth_dir(tmp_path_factory) -> Path:
    """A 60-frame synthetic sequence (seed 0)."""
    from reloc.synth import synthesize_sequence

    out = tmp_path_factory.mktemp("synth") / "synthetic_room"
    synthesize_sequence(out, n_frames=60, seed=0)
    return out
