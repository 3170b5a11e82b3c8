"""Faults: interrupted and killed builds, failing writes, concurrent readers, closed pipes.

The signal tests run ``python -m reloc build-map`` on the shared fr1_xyz sequence in a
subprocess (its own session, SIGINT at its default disposition, as in a terminal) and
signal it once its feature-extraction worker processes are running.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
from helpers import (  # noqa: F401 - faiss_single_thread is an autouse fixture
    assert_error,
    assert_one_line_error,
    faiss_single_thread,
    make_mini_sequence,
    run_cli,
    stderr_of,
)

from reloc.core.errors import MapError

SEQ_NAME = "rgbd_dataset_freiburg1_mini"
posix_only = pytest.mark.skipif(not Path("/proc/self/stat").exists(),
                                reason="needs Linux /proc and POSIX signals")


@pytest.fixture(scope="module")
def mini(tmp_path_factory, fr1_dir):
    from reloc.build.builder import build_map

    root = tmp_path_factory.mktemp("faults")
    s = make_mini_sequence(fr1_dir, root / SEQ_NAME, n_frames=4)
    build_map(s.root, root / "mini.h5", jobs=1)
    return s, root / "mini.h5"


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def partials(target: Path) -> list[Path]:
    return sorted(target.parent.glob(f".{target.name}.partial-*"))


# ------------------------------------------------------------------ signals (subprocess)


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _is_worker(pid: int) -> bool:
    try:
        return b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_build(seq_dir: Path, out: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "reloc", "build-map", str(seq_dir), "-o", str(out),
         "--jobs", "2", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        # a terminal's Ctrl-C: SIGINT at its default disposition (pytest may run with it
        # ignored, e.g. in a background job, and children would inherit that)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )


def _wait_for_workers(proc: subprocess.Popen, n: int = 2, timeout: float = 30.0) -> list[int]:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            pytest.fail(f"build ended early: {proc.returncode} {proc.communicate()}")
        workers = [c for c in _children(proc.pid) if _is_worker(c)]
        if len(workers) >= n:
            return workers
        time.sleep(0.05)
    proc.kill()
    pytest.fail("the build's worker processes did not start")


def _assert_clean_stderr(err: str, expected: str) -> None:
    assert "Traceback" not in err and "Exception" not in err, err
    assert [ln for ln in err.splitlines() if ln.strip()] == [expected], err


@posix_only
def test_ctrl_c_during_extraction_keeps_the_old_map(fr1_dir, mini, tmp_path):
    _, old = mini
    target = tmp_path / "map.h5"
    shutil.copyfile(old, target)
    before = digest(target)
    proc = _start_build(fr1_dir, target, "--overwrite")
    workers = _wait_for_workers(proc)
    time.sleep(0.7)  # well inside the extraction of 266 frames
    os.killpg(proc.pid, signal.SIGINT)  # like Ctrl-C: the whole process group
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, (out, err)
    _assert_clean_stderr(err, "reloc: interrupted")
    assert digest(target) == before
    assert partials(target) == []
    time.sleep(0.2)
    assert not any(_alive(w) for w in workers)


@posix_only
def test_sigterm_during_extraction(fr1_dir, tmp_path):
    target = tmp_path / "map.h5"
    proc = _start_build(fr1_dir, target)
    _wait_for_workers(proc)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, (out, err)
    _assert_clean_stderr(err, "reloc: terminated")
    assert not target.exists() and partials(target) == []


@posix_only
def test_sigkill_during_extraction_leaves_nothing_and_workers_exit(fr1_dir, tmp_path):
    target = tmp_path / "map.h5"
    proc = _start_build(fr1_dir, target)
    workers = _wait_for_workers(proc)
    time.sleep(0.3)
    proc.kill()
    proc.wait(timeout=10)
    # orphaned workers notice that their parent is gone and exit (they would otherwise
    # wait for work forever and keep our pipes open)
    t_end = time.monotonic() + 10
    while any(_alive(w) for w in workers) and time.monotonic() < t_end:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers)
    proc.communicate(timeout=10)
    assert not target.exists() and partials(target) == []


def test_partial_of_a_killed_build_is_removed_by_the_next_run(mini, tmp_path):
    s, _ = mini
    target = tmp_path / "map.h5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".map.h5.partial-{dead.pid}"
    stale.write_bytes(b"\x89HDF\r\n\x1a\n half a map")
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        running = tmp_path / f".map.h5.partial-{sleeper.pid}"  # a build still running
        running.write_bytes(b"in progress")
        unrelated = tmp_path / ".other.h5.partial-1"
        unrelated.write_bytes(b"x")
        r = run_cli("build-map", s.root, "-o", target, "--jobs", "1", "-q")
        assert r.exit_code == 0, stderr_of(r)
        assert not stale.exists()
        assert running.exists() and unrelated.exists()
        assert partials(target) == [running]
    finally:
        sleeper.kill()
        sleeper.wait()


# ---------------------------------------------------------------- failing writes (in-process)


def _fail_on_nth_dataset(monkeypatch, n: int, exc: BaseException) -> None:
    real = h5py.Group.create_dataset
    calls = {"n": 0}

    def create_dataset(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise exc
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", create_dataset)


@pytest.fixture
def existing(mini, tmp_path):
    s, old = mini
    target = tmp_path / "map.h5"
    shutil.copyfile(old, target)
    return s, target, digest(target)


def _build(s, target, *extra):
    return run_cli("build-map", s.root, "-o", target, "--jobs", "1", "-q", "--overwrite", *extra)


def test_interrupt_midway_through_writing(existing, monkeypatch):
    s, target, before = existing
    _fail_on_nth_dataset(monkeypatch, 9, KeyboardInterrupt())
    err = assert_error(_build(s, target), 130)
    assert err.strip() == "reloc: interrupted"
    assert digest(target) == before and partials(target) == []


def test_disk_full_while_writing(existing, monkeypatch):
    s, target, before = existing
    _fail_on_nth_dataset(monkeypatch, 12, OSError(errno.ENOSPC, "No space left on device"))
    assert_one_line_error(_build(s, target), str(target), "cannot write map",
                          "No space left on device")
    assert digest(target) == before and partials(target) == []


def test_disk_full_on_fsync(existing, monkeypatch):
    s, target, before = existing

    def fsync(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", fsync)
    assert_one_line_error(_build(s, target), "No space left on device")
    assert digest(target) == before and partials(target) == []


def test_rename_fails(existing, monkeypatch):
    s, target, before = existing

    def replace(src, dst):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(os, "replace", replace)
    assert_one_line_error(_build(s, target), "cannot write map: Permission denied")
    assert digest(target) == before and partials(target) == []


def test_unexpected_error_while_writing_removes_the_partial(existing, monkeypatch):
    s, target, before = existing
    _fail_on_nth_dataset(monkeypatch, 5, RuntimeError("h5py hiccup"))
    err = assert_error(_build(s, target), 1)
    assert "internal error: RuntimeError: h5py hiccup" in err and "--debug" in err
    assert digest(target) == before and partials(target) == []


def test_read_only_output_folder(mini, tmp_path, monkeypatch):
    s, _ = mini
    target = tmp_path / "map.h5"
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == tmp_path
                        else real(p, mode, **kw))
    assert_one_line_error(_build(s, target), str(tmp_path), "output folder is not writable")
    assert not target.exists() and partials(target) == []


def test_permission_denied_creating_the_file(mini, tmp_path, monkeypatch):
    import reloc.mapfile.mapdb

    s, _ = mini
    target = tmp_path / "map.h5"
    real = h5py.File

    def file(name, mode="r", *args, **kwargs):
        if mode == "w":
            raise PermissionError(errno.EACCES, "Permission denied", str(name))
        return real(name, mode, *args, **kwargs)

    monkeypatch.setattr(reloc.mapfile.mapdb.h5py, "File", file)
    assert_one_line_error(_build(s, target), str(target), "Permission denied")
    assert not target.exists() and partials(target) == []


def test_library_write_map_raises_map_error(tmp_path, monkeypatch):
    from helpers import fake_map_data

    from reloc.mapfile.mapdb import write_map

    _fail_on_nth_dataset(monkeypatch, 3, OSError(errno.ENOSPC, "No space left on device"))
    with pytest.raises(MapError, match="No space left on device"):
        write_map(tmp_path / "m.h5", fake_map_data())
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------- concurrent readers


def test_concurrent_queries_share_one_map(mini):
    s, m = mini
    img = s.root / s.rgb[1]
    # another process holds the map open for reading (with HDF5's default file locking)
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time, h5py; f = h5py.File(sys.argv[1], 'r'); "
         "print('open', flush=True); time.sleep(60)", str(m)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        cmd = [sys.executable, "-m", "reloc", "query", str(img), "--map", str(m),
               "--retrieval", "exact", "--json"]
        procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True) for _ in range(3)]
        with h5py.File(m, "r", locking=False):  # and this one too, in-process
            results = [p.communicate(timeout=60) for p in procs]
        for p, (out, err) in zip(procs, results, strict=True):
            assert p.returncode == 0, err
            assert json.loads(out)["status"] == "localized"
    finally:
        holder.kill()
        holder.wait()


def test_map_replaced_while_a_reader_has_it_open(mini, tmp_path):
    """--overwrite renames a new file over the map: an open reader keeps the old one."""
    from reloc.mapfile.mapdb import read_map

    s, m = mini
    target = tmp_path / "map.h5"
    shutil.copyfile(m, target)
    with h5py.File(target, "r", locking=False) as h5:
        n_before = len(h5["frames/index"])
        r = run_cli("build-map", s.root, "-o", target, "--jobs", "1", "-q", "--overwrite",
                    "--holdout-every", "2")
        assert r.exit_code == 0, stderr_of(r)
        assert len(h5["frames/index"]) == n_before
    assert read_map(target).n_frames == 2


# -------------------------------------------------------------------------- closed pipes


def test_query_json_into_head(mini):
    s, m = mini
    imgs = [str(s.root / rel) for rel in s.rgb] * 10  # far more than head reads
    proc = subprocess.Popen(
        [sys.executable, "-m", "reloc", "query", *imgs, "--map", str(m), "--retrieval",
         "exact", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()  # like `| head -1`
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert json.loads(first)["status"] == "localized"
    assert proc.returncode == 0, err
    assert err == "", err


def test_info_into_a_closed_pipe(mini):
    _, m = mini
    proc = subprocess.Popen([sys.executable, "-m", "reloc", "info", str(m), "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # the reader is gone before anything is written
    err = proc.stderr.read().decode()
    proc.wait(timeout=60)
    assert proc.returncode == 0, err
    assert err == "", err


def test_python_dash_m_reloc_works():
    r = subprocess.run([sys.executable, "-m", "reloc", "--version"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("reloc, version")


# -------------------------------------------------------- decoder messages on stderr


def test_decoder_messages_stay_off_stderr_across_threads(tmp_path, capfd):
    """libpng prints on file descriptor 2; reloc.io.images catches that (so the CLI's error is
    one line) without losing fd 2 when several threads decode at once."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    import numpy as np

    from reloc.core.errors import ImageError
    from reloc.io.images import read_gray

    rng = np.random.default_rng(3)
    good = tmp_path / "good.png"
    good.write_bytes(cv2.imencode(".png", rng.integers(0, 256, (64, 64), np.uint8))[1])
    data = bytearray(good.read_bytes())
    data[100] ^= 0xFF  # inside the compressed data: libpng complains
    bad = tmp_path / "bad.png"
    bad.write_bytes(bytes(data))
    before = os.fstat(2)

    def read(p):
        try:
            read_gray(p)
            return "ok"
        except ImageError as exc:
            return str(exc)

    with ThreadPoolExecutor(4) as pool:
        results = list(pool.map(read, [good, bad] * 20))
    after = os.fstat(2)
    assert (after.st_dev, after.st_ino) == (before.st_dev, before.st_ino)
    assert results[0::2] == ["ok"] * 20
    assert all("not a readable image (libpng" in r for r in results[1::2])
    os.write(2, b"still here\n")
    err = capfd.readouterr().err
    assert "libpng" not in err and "still here" in err
