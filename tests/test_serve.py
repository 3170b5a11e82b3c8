"""``reloc serve`` end to end: real server processes on free ports, spoken to over HTTP.

The answers must equal ``reloc query --json`` on the same images (timings aside), and
``reloc query --server`` must print what the local query prints. Every refusal is
checked by its status and JSON error. The slow requests of the queue and SIGTERM tests
are real queries made slow by their settings (exact retrieval, 100 candidates, an
unreachable ``min_inliers``), not a hook in the server. The map-loading and timeout
states are tested in-process with a map whose loading (or query) waits on an event.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import fake_map_data, run_cli, stderr_of, tum_rows

if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
    import httpx  # the test extra includes it: under CI its absence is a failure
else:
    httpx = pytest.importorskip("httpx", reason="pip install -e '.[test]' (the serve extra)")

SLOW = {"top_k": "100", "min_inliers": "10000"}  # with exact retrieval: ~1 s per query


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``reloc serve`` in a subprocess; ``stderr`` holds its access log."""

    def __init__(self, tmp: Path, map_path: Path, *args: str, token: str | None = None,
                 preexec_fn=None):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = tmp / f"serve-{self.port}.log"
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._err = self.log.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "reloc", "serve", "--map", str(map_path), "--port",
             str(self.port), *args], stdout=subprocess.DEVNULL, stderr=self._err,
            preexec_fn=preexec_fn)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, self.stderr()
            try:
                if httpx.get(self.url + "/v1/health", headers=self.headers,
                             timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        raise AssertionError("server not ready in 60 s: " + self.stderr())

    def stderr(self) -> str:
        self._err.flush()
        return self.log.read_text(errors="replace")

    def access_log(self) -> list[dict]:
        return [json.loads(ln) for ln in self.stderr().splitlines() if ln.startswith("{")]

    def post(self, image: bytes, name: str = "", **fields: str):
        data = {**fields, **({"name": name} if name else {})}
        return httpx.post(self.url + "/v1/localize", files={"image": ("q.png", image)},
                          data=data, headers=self.headers, timeout=60)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self._err.close()


@pytest.fixture(scope="module")
def images(fr1_dir: Path) -> list[Path]:
    """Six held-out fr1 frames (rgb.txt rows 0, 45, ..., 225: index % 5 == 0)."""
    rows = tum_rows(fr1_dir / "rgb.txt")
    return [fr1_dir / rows[i][1] for i in range(0, 230, 45)]


@pytest.fixture(scope="module")
def reference(fr1_map: Path, images: list[Path]) -> dict[str, dict]:
    """``reloc query --json`` on ``images``, keyed by the image path as printed."""
    res = run_cli("query", "--map", fr1_map, "--json", *images, "-q")
    assert res.exit_code == 0, stderr_of(res)
    lines = [json.loads(ln) for ln in res.stdout.splitlines()]
    assert len(lines) == len(images) and all(d["status"] == "localized" for d in lines)
    return {d["image"]: d for d in lines}


def _without_timings(d: dict) -> dict:
    return {k: v for k, v in d.items() if k != "timings_ms"}


@pytest.fixture(scope="module")
def server(tmp_path_factory, fr1_map: Path):
    s = Server(tmp_path_factory.mktemp("serve"), fr1_map, "--workers", "2", "--max-body-mb", "1")
    yield s
    s.stop()


def _wrong_size_png(path: Path) -> bytes:
    small = cv2.resize(cv2.imread(str(path)), (320, 240))
    return cv2.imencode(".png", small)[1].tobytes()


# ------------------------------------------------------------------- answers


def test_answers_equal_reloc_query_json(server, images, reference, fr1_map):
    for path in images:
        r = server.post(path.read_bytes(), name=str(path))
        assert r.status_code == 200, r.text
        got = r.json()
        ref = reference[str(path)]
        assert list(got) == list(ref)  # same fields in the same order
        assert _without_timings(got) == _without_timings(ref)
        assert got["timestamp"] == pytest.approx(float(path.stem))
    # raw body, name and a setting in the query string; the setting takes effect
    path = images[0]
    r = httpx.post(server.url + "/v1/localize", content=path.read_bytes(),
                   params={"name": str(path), "top_k": "1"},
                   headers={"Content-Type": "image/png"}, timeout=60)
    assert r.status_code == 200, r.text
    assert r.json()["n_candidates"] == 1 and reference[str(path)]["n_candidates"] == 5
    assert r.json()["pose"] == reference[str(path)]["pose"]
    # GET /v1/map is reloc info --json
    info = run_cli("info", fr1_map, "--json")
    assert httpx.get(server.url + "/v1/map").json() == json.loads(info.stdout)
    health = httpx.get(server.url + "/v1/health").json()
    assert health["status"] == "ready" and health["workers"] == 2
    assert httpx.get(server.url + "/docs").status_code == 200
    assert "/v1/localize" in httpx.get(server.url + "/openapi.json").json()["paths"]


def test_reloc_query_server_prints_what_the_local_query_prints(server, images, fr1_map,
                                                               tmp_path):
    remote = run_cli("query", "--server", server.url, "--json", "--jobs", "2", *images)
    local = run_cli("query", "--map", fr1_map, "--json", *images)
    assert remote.exit_code == local.exit_code == 0, stderr_of(remote)
    r_lines, l_lines = remote.stdout.splitlines(), local.stdout.splitlines()
    assert [_without_timings(json.loads(a)) for a in r_lines] == \
        [_without_timings(json.loads(b)) for b in l_lines]
    # the human output too (timings line aside), and a single image's exit code
    one_r = run_cli("query", "--server", server.url, images[1])
    one_l = run_cli("query", "--map", fr1_map, images[1])
    assert one_r.exit_code == one_l.exit_code == 0
    assert one_r.stdout.splitlines()[:-1] == one_l.stdout.splitlines()[:-1]
    # a bad image reads the same: the same one-line error, exit 2; but the hint differs:
    # a client cannot pass --camera, the server's camera was chosen when it started
    bad = tmp_path / "small.png"
    bad.write_bytes(_wrong_size_png(images[0]))
    err_r = run_cli("query", "--server", server.url, bad)
    err_l = run_cli("query", "--map", fr1_map, bad)
    assert err_r.exit_code == err_l.exit_code == 2
    what = f"reloc: error: {bad}: image is 320x240, the camera model expects 640x480 ("
    assert stderr_of(err_l).startswith(what) and "pass --camera" in stderr_of(err_l)
    assert stderr_of(err_r).strip() == what + (
        "this server was started with the map's camera 'fr1', which takes 640x480 images: "
        "send images of that camera at that size)")
    # options that belong to the server are refused
    assert run_cli("query", "--server", server.url, "--retrieval", "exact",
                   images[0]).exit_code == 2


def test_concurrent_clients_all_answered_correctly(server, images, reference):
    results: list = []
    errors: list = []

    def client(i: int) -> None:
        try:
            for k in range(3):
                path = images[(i + k) % len(images)]
                r = server.post(path.read_bytes(), name=str(path))
                results.append((path, r.status_code, r.json()))
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=client, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors and len(results) == 24
    for path, status, got in results:
        assert status == 200, got
        assert _without_timings(got) == _without_timings(reference[str(path)])


# ----------------------------------------------------------------- bad input


def test_bad_input_is_a_4xx_json_error(server, images):
    good = images[0].read_bytes()

    def check(r, status: int, where, fragment: str) -> None:
        assert r.status_code == status, (r.status_code, r.text)
        body = r.json()
        assert body["where"] == where and fragment in body["error"], body

    big = np.random.default_rng(0).integers(0, 256, 1_200_000, np.uint8).tobytes()
    check(server.post(big), 413, "body", "larger than 1048576 bytes")
    # no Content-Length (chunked): the limit is counted while reading
    check(httpx.post(server.url + "/v1/localize", content=iter([big[:600_000], big[600_000:]]),
                     headers={"Content-Type": "image/png"}), 413, "body", "larger than")
    check(server.post(b"not an image at all", name="junk.png"), 400, "junk.png",
          "not a readable image")
    check(httpx.post(server.url + "/v1/localize", content=good,
                     headers={"Content-Type": "text/plain"}), 415, "content-type",
          "unsupported content type 'text/plain'")
    check(httpx.post(server.url + "/v1/localize", data={"name": "x"},
                     files={"other": ("x.png", good)}), 422, "other", "unexpected file field")
    check(server.post(_wrong_size_png(images[0]), name="small.png"), 422, "small.png",
          "image is 320x240, the camera model expects 640x480")
    check(server.post(good, top_kk="3"), 422, "top_kk", "unknown setting")
    check(server.post(good, ratio="1.5"), 422, "ratio", "out of range")
    check(server.post(good, top_k="many"), 422, "top_k", "'many' is not int")
    check(server.post(good, min_inliers="3"), 422, "min_inliers", "out of range")
    check(server.post(good, ratio="nan"), 422, "ratio", "not a finite number")
    check(server.post(good, timestamp="noon"), 422, "timestamp", "not a number")
    # the server is still answering, and logged every request as a JSON line
    assert server.post(good).json()["status"] == "localized"
    log = server.access_log()
    statuses = [e["status"] for e in log if e["path"] == "/v1/localize"]
    assert {413, 400, 415, 422, 200} <= set(statuses) and 500 not in statuses
    assert all(e["latency_ms"] >= 0 and e["method"] for e in log)


# ------------------------------------------------------------------------ auth


def test_token_required_when_given(tmp_path, fr1_map, images, reference):
    token_file = tmp_path / "token"
    token_file.write_text("s3cret-token\n")
    # (and the two workers as threads of the server: the same answers)
    s = Server(tmp_path, fr1_map, "--token-file", str(token_file), "--in-process",
               token="s3cret-token")
    try:
        health = httpx.get(s.url + "/v1/health", headers=s.headers).json()
        assert health["worker_mode"] == "threads" and health["workers"] == 2
        path = images[2]
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret-token"}):
            r = httpx.post(s.url + "/v1/localize", files={"image": ("q.png", path.read_bytes())},
                           headers=headers)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
            assert r.json()["where"] == "authorization"
        assert httpx.get(s.url + "/v1/map").status_code == 401
        r = s.post(path.read_bytes(), name=str(path))
        assert r.status_code == 200
        assert _without_timings(r.json()) == _without_timings(reference[str(path)])
        res = run_cli("query", "--server", s.url, "--token-file", token_file, "--json", path)
        assert res.exit_code == 0
        assert _without_timings(json.loads(res.stdout)) == _without_timings(reference[str(path)])
        res = run_cli("query", "--server", s.url, "--json", path)
        assert res.exit_code == 2 and "missing or wrong bearer token" in stderr_of(res)
    finally:
        s.stop()


def test_non_loopback_address_needs_a_token_or_insecure(tmp_path):
    res = run_cli("serve", "--map", tmp_path / "none.h5", "--host", "0.0.0.0")
    assert res.exit_code == 2 and "--token-file, or --insecure" in stderr_of(res)
    res = run_cli("serve", "--map", tmp_path / "none.h5", "--certfile", tmp_path / "c.pem")
    assert res.exit_code == 2 and "--certfile and --keyfile go together" in stderr_of(res)


# ------------------------------------------------------------ load, shutdown


def _health(s: Server) -> tuple[int, dict]:
    r = httpx.get(s.url + "/v1/health", timeout=10)
    return r.status_code, r.json()


def _wait_admitted(s: Server, n: int) -> None:
    """Until ``s`` has ``n`` requests running or queued (at most 30 s)."""
    deadline = time.monotonic() + 30
    while _health(s)[1]["admitted"] < n:
        assert time.monotonic() < deadline
        time.sleep(0.01)


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory, fr1_map: Path):
    s = Server(tmp_path_factory.mktemp("slow"), fr1_map, "--retrieval", "exact",
               "--workers", "1", "--queue", "1")
    yield s
    s.stop()


def test_full_queue_is_503_with_retry_after(slow_server, images):
    image = images[3].read_bytes()
    barrier = threading.Barrier(6)
    out: list = []

    def client() -> None:
        barrier.wait()
        out.append(slow_server.post(image, **SLOW))

    threads = [threading.Thread(target=client) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    busy = [r for r in out if r.status_code == 503]
    done = [r for r in out if r.status_code == 200]
    assert len(busy) + len(done) == 6 and len(busy) >= 1 and len(done) >= 2
    assert busy[0].headers["retry-after"] == "1" and "busy" in busy[0].json()["error"]
    # the answers are real: no match, for the reason the settings force
    assert all(r.json()["status"] == "no_match" and "too few inliers" in r.json()["reason"]
               for r in done)


def test_sigterm_finishes_requests_in_flight_and_refuses_new_ones(slow_server, images):
    image = images[3].read_bytes()
    out: list = []
    t = threading.Thread(target=lambda: out.append(slow_server.post(image, **SLOW)))
    t.start()
    _wait_admitted(slow_server, 1)
    slow_server.proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    assert t.is_alive(), "the slow request finished before the refusal could be checked"
    with pytest.raises(httpx.ConnectError):
        httpx.get(slow_server.url + "/v1/health", timeout=5)
    t.join(60)
    assert out and out[0].status_code == 200 and out[0].json()["status"] == "no_match"
    assert slow_server.proc.wait(30) == 143  # reloc's exit code for SIGTERM
    assert "Traceback" not in slow_server.stderr()


# ------------------------------------------------------------ worker processes


@pytest.fixture(scope="module")
def pool_server(tmp_path_factory, fr1_map: Path):
    s = Server(tmp_path_factory.mktemp("pool"), fr1_map, "--retrieval", "exact",
               "--workers", "2", "--queue", "2")
    yield s
    s.stop()




def _running(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _descendants(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        for child in (task / "children").read_text().split():
            out += [int(child), *_descendants(int(child))]
    return out


def test_a_killed_worker_fails_its_request_and_is_replaced(pool_server, images):
    status, health = _health(pool_server)
    assert status == 200 and health["worker_mode"] == "processes"
    old = health["worker_pids"]
    assert len(old) == 2 and all(_running(p) for p in old)
    image = images[0].read_bytes()
    before = pool_server.post(image, name="a.png")
    assert before.status_code == 200 and before.json()["status"] == "localized"
    out: list = []
    threads = [threading.Thread(target=lambda: out.append(pool_server.post(images[3].read_bytes(),
                                                                           **SLOW)))
               for _ in range(2)]
    for t in threads:
        t.start()
    _wait_admitted(pool_server, 2)
    time.sleep(0.3)  # both queries are in the workers
    os.kill(old[0], signal.SIGKILL)
    seen = []
    deadline = time.monotonic() + 60
    while True:
        status, health = _health(pool_server)
        seen.append((status, health["status"], health["workers_ready"]))
        if status == 200 and old[0] not in health["worker_pids"]:
            break
        assert time.monotonic() < deadline, seen
        time.sleep(0.02)
    for t in threads:
        t.join(60)
    # the killed worker's request: a clear 503; the other one's: its real answer
    by_status = sorted(out, key=lambda r: r.status_code)
    assert [r.status_code for r in by_status] == [200, 503], [r.text for r in out]
    assert by_status[0].json()["status"] == "no_match"
    died = by_status[1].json()
    assert died["error"] == (f"worker process {old[0]} died (killed by signal 9) while "
                             "answering this request")
    assert died["where"] == "/v1/localize" and by_status[1].headers["retry-after"] == "1"
    # health was 503 while the replacement loaded the map, then 200 with a new process
    assert (503, "replacing a worker", 1) in seen
    new = health["worker_pids"]
    assert len(new) == 2 and old[0] not in new and old[1] in new and not _running(old[0])
    # the replacement answers as the others did, side by side with them
    again: list = []
    threads = [threading.Thread(target=lambda: again.append(pool_server.post(image,
                                                                             name="a.png")))
               for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert [r.status_code for r in again] == [200] * 4
    assert all(_without_timings(r.json()) == _without_timings(before.json()) for r in again)
    # an idle worker that dies is noticed without a request, and replaced; the requests
    # meanwhile go to the live one
    os.kill(new[1], signal.SIGKILL)
    deadline = time.monotonic() + 10
    while _health(pool_server)[1]["status"] != "replacing a worker":
        assert time.monotonic() < deadline
        time.sleep(0.02)
    meanwhile = pool_server.post(image, name="a.png")
    assert meanwhile.status_code == 200, meanwhile.text
    deadline = time.monotonic() + 60
    while not (_health(pool_server)[0] == 200 and new[1] not in _health(pool_server)[1][
            "worker_pids"]):
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert "Traceback" not in pool_server.stderr()


def test_sigterm_stops_the_worker_processes(pool_server, images):
    workers = _health(pool_server)[1]["worker_pids"]
    children = _descendants(pool_server.proc.pid)
    assert set(workers) <= set(children) and all(_running(p) for p in workers)
    out: list = []
    t = threading.Thread(target=lambda: out.append(pool_server.post(images[3].read_bytes(),
                                                                    **SLOW)))
    t.start()
    _wait_admitted(pool_server, 1)
    time.sleep(0.2)
    pool_server.proc.send_signal(signal.SIGTERM)
    t.join(60)
    assert out and out[0].status_code == 200 and out[0].json()["status"] == "no_match"
    assert pool_server.proc.wait(60) == 143
    deadline = time.monotonic() + 10
    while any(_running(p) for p in children):  # no orphans: the workers, the tracker
        assert time.monotonic() < deadline, [p for p in children if _running(p)]
        time.sleep(0.05)
    assert "Traceback" not in pool_server.stderr()


# ----------------------------------------------------- in-process: load, timeout


def _blocking_app(tmp_path, monkeypatch, *, block_load=None, block_query=None, **config):
    from reloc.localization.localize import LocalizeConfig, Localizer
    from reloc.service.app import ServeConfig, Service, create_app

    map_file = tmp_path / "fake.h5"
    map_file.write_bytes(b"x")
    localizer = Localizer(fake_map_data(), LocalizeConfig(retrieval="exact"))
    if block_query is not None:
        real = localizer.localize
        monkeypatch.setattr(localizer, "localize",
                            lambda q: (block_query.wait(30), real(q))[1])

    def load():
        if block_load is not None:
            assert block_load.wait(30)
        return localizer

    service = Service(load, map_file, ServeConfig(processes=False, **config))
    return service, create_app(service)


def _png(width=640, height=480) -> bytes:
    img = np.random.default_rng(1).integers(0, 256, (height, width), np.uint8)
    return cv2.imencode(".png", img)[1].tobytes()


def test_health_is_503_until_the_map_is_loaded(tmp_path, monkeypatch):
    from starlette.testclient import TestClient

    from reloc.mapfile.mapdb import describe_map

    loaded = threading.Event()
    service, app = _blocking_app(tmp_path, monkeypatch, block_load=loaded)
    with TestClient(app) as client:
        r = client.get("/v1/health")
        assert r.status_code == 503 and r.json()["status"] == "loading"
        r = client.post("/v1/localize", content=_png(), headers={"Content-Type": "image/png"})
        assert r.status_code == 503 and r.headers["retry-after"] == "1"
        assert r.json()["error"] == "the map is loading"
        assert client.get("/v1/map").status_code == 503
        loaded.set()
        deadline = time.monotonic() + 10
        while client.get("/v1/health").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert client.get("/v1/map").json() == describe_map(service.pool.localizer.data,
                                                            tmp_path / "fake.h5")
        r = client.post("/v1/localize", content=_png(), headers={"Content-Type": "image/png"})
        assert r.status_code == 200 and r.json()["status"] == "no_match"


def test_request_timeout_is_504_and_the_query_keeps_its_place(tmp_path, monkeypatch):
    from starlette.testclient import TestClient

    release = threading.Event()
    service, app = _blocking_app(tmp_path, monkeypatch, block_query=release, workers=1,
                                 queue=0, timeout_s=0.2)
    with TestClient(app) as client:
        while client.get("/v1/health").status_code != 200:
            time.sleep(0.01)
        r = client.post("/v1/localize", content=_png(), headers={"Content-Type": "image/png"})
        assert r.status_code == 504 and "no answer within 0.2 s" in r.json()["error"]
        # the query still runs: it holds the only place until it ends
        assert client.get("/v1/health").json()["admitted"] == 1
        r = client.post("/v1/localize", content=_png(), headers={"Content-Type": "image/png"})
        assert r.status_code == 503
        release.set()
        deadline = time.monotonic() + 10
        while client.get("/v1/health").json()["admitted"] != 0:
            assert time.monotonic() < deadline
            time.sleep(0.01)


def test_a_map_that_cannot_be_loaded_is_reported(tmp_path):
    from reloc.core.errors import MapError
    from reloc.service.app import ServeConfig, Service

    stopped = []

    def load():
        raise MapError("not an HDF5 file", where=tmp_path / "bad.h5")

    service = Service(load, tmp_path / "bad.h5", ServeConfig(processes=False),
                      on_load_error=stopped.append)
    service.pool._load_map()
    status, body = service.health()
    assert status == 503 and body["status"] == "failed" and "not an HDF5 file" in body["error"]
    assert isinstance(stopped[0], MapError)
    res = run_cli("serve", "--map", tmp_path / "missing.h5", "--port", str(_free_port()))
    assert res.exit_code == 2 and stderr_of(res).strip().splitlines()[-1].startswith(
        "reloc: error: ")


def test_settings_defaults_are_localize_config_defaults():
    from reloc.localization.localize import LocalizeConfig
    from reloc.localization.settings import QUERY_SETTINGS

    config = LocalizeConfig()
    for name, s in QUERY_SETTINGS.items():
        field = "pnp_ransac_px" if name == "ransac_px" else name
        assert getattr(config, field) == s.default, name


def test_serve_without_the_extra_names_it(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "fastapi" else real(name, *a))
    res = run_cli("serve", "--map", tmp_path / "m.h5")
    assert res.exit_code == 2
    lines = stderr_of(res).strip().splitlines()
    assert lines == ["reloc: error: reloc serve needs the 'serve' extra (fastapi is not "
                     'installed) (pip install "reloc[serve]")']


# ------------------------------------------ the OpenAPI document, /docs, Ctrl-C
# (on a small synthetic map: these need no real data)


@pytest.fixture(scope="module")
def synth_map(tmp_path_factory) -> Path:
    """A 15-frame synthetic recording mapped, every 5th frame held out."""
    from reloc.build.builder import build_map
    from reloc.retrieval.index import DEFAULT_INDEX
    from reloc.synth import synthesize_sequence

    tmp = tmp_path_factory.mktemp("synth_serve")
    synthesize_sequence(tmp / "room", n_frames=15, seed=0)
    build_map(tmp / "room", tmp / "room.h5", holdout_every=5, holdout_offset=0, jobs=1,
              index=DEFAULT_INDEX)
    return tmp / "room.h5"


TOKEN = "t0ken-for-schemathesis"


@pytest.fixture(scope="module")
def synth_server(tmp_path_factory, synth_map: Path):
    tmp = tmp_path_factory.mktemp("synth_server")
    (tmp / "token").write_text(TOKEN)
    s = Server(tmp, synth_map, "--workers", "1", "--token-file", str(tmp / "token"),
               token=TOKEN)
    yield s
    s.stop()


def test_the_document_states_statuses_schemas_and_ranges(synth_server):
    from reloc.localization.settings import QUERY_SETTINGS

    doc = httpx.get(synth_server.url + "/openapi.json", headers=synth_server.headers).json()
    localize = doc["paths"]["/v1/localize"]["post"]
    assert set(localize["responses"]) == {"200", "400", "401", "413", "415", "422", "503",
                                          "504"}
    assert localize["responses"]["200"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Localization"}
    for status in ("400", "401", "413", "415", "422", "503", "504"):
        assert localize["responses"][status]["content"]["application/json"]["schema"] == {
            "$ref": "#/components/schemas/Error"}, status
    assert "Retry-After" in localize["responses"]["503"]["headers"]
    # every operation: 401 with the bearer scheme (the server has a token)
    for path, item in doc["paths"].items():
        for op in item.values():
            assert "401" in op["responses"] and op["security"] == [{"bearer": []}], path
    assert doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    # the ranges are constraints, the same as QUERY_SETTINGS' (query and form alike)
    form = localize["requestBody"]["content"]["multipart/form-data"]["schema"]["properties"]
    query = {p["name"]: p["schema"] for p in localize["parameters"]}
    expected = {"top_k": ("integer", {"minimum": 1, "maximum": 100}),
                "ratio": ("number", {"exclusiveMinimum": 0.0, "maximum": 1.0}),
                "mutual": ("boolean", {}),
                "min_matches": ("integer", {"minimum": 4}),
                "min_inliers": ("integer", {"minimum": 4}),
                "min_match_ratio": ("number", {"minimum": 0.0, "maximum": 1.0}),
                "ransac_px": ("number", {"exclusiveMinimum": 0.0, "maximum": 50.0}),
                "max_position_std_m": ("number", {"exclusiveMinimum": 0.0, "maximum": 100.0})}
    assert set(expected) == set(QUERY_SETTINGS)
    for name, (kind, bounds) in expected.items():
        for schema in (form[name], query[name]):
            got = {k: v for k, v in schema.items() if k in ("minimum", "maximum",
                                                              "exclusiveMinimum")}
            assert schema["type"] == kind and got == bounds, (name, schema)
    assert doc["components"]["schemas"]["Error"]["required"] == ["error", "where"]
    assert "HTTPValidationError" not in doc["components"]["schemas"]


def test_schemathesis_finds_nothing_with_all_checks(synth_server, synth_map, tmp_path):
    """schemathesis (examples, coverage and fuzzing phases, every check) against the
    running server: every answer's status, content type, headers and body must be what
    the document says, schema-valid requests accepted, invalid ones refused."""
    out = tmp_path / "schemathesis.txt"
    env = {**os.environ, "SCHEMATHESIS_HOOKS": str(Path(__file__).with_name(
        "schemathesis_hooks.py")), "RELOC_TEST_FRAMES": str(synth_map.parent / "room" / "rgb")}
    with out.open("wb") as f:
        rc = subprocess.run(
            [sys.executable, "-m", "schemathesis.cli", "run",
             synth_server.url + "/openapi.json", "--checks", "all",
             "--header", f"Authorization: Bearer {TOKEN}", "--max-examples", "25",
             "--seed", "1", "--workers", "1", "--no-color", "--request-timeout", "60",
             "--report-dir", str(tmp_path / "report")],
            stdout=f, stderr=subprocess.STDOUT, env=env, timeout=300, cwd=tmp_path).returncode
    text = out.read_text(errors="replace")
    assert rc == 0, "\n".join(ln[:300] for ln in text.splitlines()[-80:])
    assert "No issues found" in text
    # it sent real queries (answered 200 and checked against the schema), refusals of
    # each kind, and requests without the token
    seen = {(e["path"], e["status"]) for e in synth_server.access_log()}
    assert {("/v1/localize", s) for s in (200, 401, 415, 422)} <= seen, seen
    assert {("/v1/health", 200), ("/v1/map", 200), ("/v1/map", 401)} <= seen, seen


def test_docs_pages_need_no_internet(synth_server):
    import re

    for page, script in (("/docs", "swagger-ui-bundle.js"), ("/redoc", "redoc.standalone.js")):
        html = httpx.get(synth_server.url + page, headers=synth_server.headers).text
        assert not re.search(r"(src|href)=[\"']?(https?:)?//", html), html  # no other host
        urls = re.findall(r"(?:src|href)=[\"']?(/[^\"' >]+)", html)
        assert any(u.endswith(script) for u in urls), urls
        for url in urls:
            r = httpx.get(synth_server.url + url, headers=synth_server.headers)
            assert r.status_code == 200 and len(r.content) > 1000, url
        assert "/openapi.json" in html
    js = httpx.get(synth_server.url + "/docs-assets/swagger-ui-bundle.js",
                   headers=synth_server.headers).text
    assert "SwaggerUIBundle" in js


def test_wrong_size_names_the_servers_camera(synth_server, synth_map, tmp_path):
    frame = sorted((synth_map.parent / "room" / "rgb").glob("*.png"))[0]
    r = synth_server.post(_wrong_size_png(frame), name="small.png")
    assert r.status_code == 422
    assert r.json() == {
        "error": "image is 320x240, the camera model expects 640x480", "where": "small.png",
        "hint": "this server was started with the map's camera 'camera', which takes "
                "640x480 images: send images of that camera at that size"}
    # with --camera: that camera is named (and a Ctrl-C ends the server with 130)
    s = Server(tmp_path, synth_map, "--workers", "1", "--camera", "fr3")
    try:
        r = s.post(_wrong_size_png(frame), name="small.png")
        assert r.status_code == 422 and r.json()["hint"].startswith(
            "this server was started with --camera 'fr3', which takes 640x480 images")
        s.proc.send_signal(signal.SIGINT)
        assert s.proc.wait(30) == 130
        assert "reloc: interrupted" in s.stderr()
    finally:
        s.stop()


def test_sigint_exits_130_also_when_it_was_ignored_at_start(synth_map, tmp_path):
    """A background job of a non-interactive shell (``reloc serve ... &``) starts with
    SIGINT ignored; uvicorn stops on it all the same, and the exit code must say so
    (it was 0: uvicorn's re-raise of the signal hit the ignoring handler)."""
    s = Server(tmp_path, synth_map, "--workers", "2",
               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        assert _health(s)[0] == 200
        s.proc.send_signal(signal.SIGINT)
        assert s.proc.wait(60) == 130
        assert "reloc: interrupted" in s.stderr() and "Traceback" not in s.stderr()
    finally:
        s.stop()


def test_the_document_covers_an_added_endpoint(tmp_path, monkeypatch):
    """An endpoint added by a router gets the token's 401 and the error schema of its
    parameters' 422 in the document, and answers a bad parameter in that schema."""
    from fastapi import APIRouter
    from starlette.testclient import TestClient

    from reloc.service.app import create_app

    router = APIRouter()

    @router.post("/v1/echo/{n}")
    async def echo(n: int):
        return {"n": n}

    service, _ = _blocking_app(tmp_path, monkeypatch, token="tok")
    client = TestClient(create_app(service, routers=[router]))
    headers = {"Authorization": "Bearer tok"}
    doc = client.get("/openapi.json", headers=headers).json()
    answers = doc["paths"]["/v1/echo/{n}"]["post"]["responses"]
    assert answers["401"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Error"}
    assert answers["422"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/Error"}
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    r = client.post("/v1/echo/x", headers=headers)
    assert r.status_code == 422 and r.json()["where"] == "n" and r.json()["error"]
    assert client.post("/v1/echo/7", headers=headers).json() == {"n": 7}
    assert client.post("/v1/echo/7").status_code == 401
    r = client.get("/v1/nothing", headers=headers)
    assert r.status_code == 404 and r.json() == {"error": "Not Found", "where": "/v1/nothing"}
