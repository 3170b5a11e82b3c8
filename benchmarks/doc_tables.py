"""The results tables of README.md and docs/*.md, generated from benchmarks/results/*.json.

A table lives in a markdown file between two markers::

    <!-- table:NAME -->
    ...generated: the table and a line naming the results file it comes from...
    <!-- /table -->

``python -m benchmarks.doc_tables --write`` rewrites every such region from the JSON;
``--check`` rewrites nothing and exits 1 when a region differs from what the JSON gives
(tests/test_docs.py runs the check). So a number in a table is the JSON's number, rounded
as the column says, and a new benchmark run updates the docs with one command. Prose does
not quote measurements; it points at these tables. This module imports nothing of reloc.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO_DIR = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO_DIR / "benchmarks" / "results"
DOC_FILES = ("README.md", "docs/*.md")

REGION = re.compile(r"(<!-- table:(?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- /table -->)",
                    re.DOTALL)

Results = Callable[[str], dict[str, Any]]


# ---------------------------------------------------------------------------- formatting

def pct(x: float | None) -> str:
    """A fraction as a percentage: ``0.902`` -> ``90.2 %``, ``1.0`` -> ``100 %``."""
    if x is None:
        return "–"
    if x == 1.0:
        return "100 %"
    return f"{100 * x:.1f} %"


def num(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{x:,.{digits}f}"


def ms(x: float | None) -> str:
    """Milliseconds: two decimals below 1, one below 100, none from 100."""
    if x is None:
        return "–"
    if x < 1:
        return f"{x:.2f}"
    if x < 100:
        return f"{x:.1f}"
    return f"{x:,.0f}"


def ratio(x: float) -> str:
    return f"{x:.2f}"


def cm_deg(cm: float | None, deg: float | None) -> str:
    if cm is None or deg is None:
        return "–"
    return f"{cm:.2f} cm / {deg:.2f}°"


def wrap(text: str, width: int = 110) -> str:
    """Wrap prose at spaces, never inside a `code span` or a [link](target)."""
    tokens = re.findall(r"(?:`[^`]*`|\[[^\]]*\]\([^)]*\)|[^\s`\[])+|\[", text)
    lines: list[str] = []
    line = ""
    for tok in tokens:
        if line and len(line) + 1 + len(tok) > width:
            lines.append(line)
            line = tok
        else:
            line = f"{line} {tok}" if line else tok
    if line:
        lines.append(line)
    return "\n".join(lines)


def table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def short_sequence(name: str) -> str:
    """``rgbd_dataset_freiburg1_xyz`` or ``freiburg1_xyz`` -> ``fr1_xyz``."""
    return re.sub(r"^(rgbd_dataset_)?freiburg(\d)_", r"fr\2_", name)


def command_of(prov: dict[str, Any]) -> str:
    """The benchmark command of a results file, without interpreter path or work folders."""
    cmd = prov.get("command", "")
    words = cmd.split()
    if "-m" in words:
        words = ["python"] + words[words.index("-m"):]
    out: list[str] = []
    skip = False
    for w in words:
        if skip:
            skip = False
            continue
        if w in ("--workdir", "--out", "--cache"):
            skip = True
            continue
        out.append(w)
    return " ".join(out)


def source_line(results: Results, names: list[str], doc: Path) -> str:
    """The line under a table: which results file(s), the command, date and commit."""
    parts = []
    def link(path: str) -> str:
        return Path(os.path.relpath(REPO_DIR / path, doc.parent)).as_posix()

    for name in names:
        d = results(name)
        if "/" in name:  # a file of the repository, e.g. an example report's summary.json
            parts.append(f"[`{Path(name).name}`]({link(name)}) (`reloc evaluate`, reloc "
                         f"{d.get('reloc_version', '?')}, {d.get('created_utc', '')[:10]})")
            continue
        prov = d.get("provenance", {})
        git = prov.get("git") or {}
        commit = (git.get("commit") or "")[:7]
        dirty = " + local changes" if git.get("dirty") else ""
        when = d.get("time_utc", "")[:10]
        parts.append(f"[`{name}.json`]({link(f'benchmarks/results/{name}.json')}) "
                     f"(`{command_of(prov)}`, {when}, "
                     f"commit {commit}{dirty})")
    return wrap("Source: " + "; ".join(parts) + ".")


# ---------------------------------------------------------------------------- the tables
# Each returns (markdown table, results files it reads).

def _protocol_rows(results: Results, protocol: str, mode: str | None) -> list[dict[str, Any]]:
    rows = [r for r in results("protocols")["rows"] if r["protocol"] == protocol]
    return [r for r in rows if mode is None or r["mode"] == mode]


PROTOCOL_SPLITS = {
    "revisit": ("map the first half of the recording by time, query every frame of the second half "
                "(7-Scenes: the first 125 of its 250 shared frames)"),
    "sparse": ("map every N-th frame with depth and a pose (N = 10, 20, 30; 7-Scenes: 10), query "
               "all the others"),
    "wide": ("wide baseline: of the recording's keyframes (fr3_teddy: 15° apart, fr1_xyz: 1 s "
             "apart) map every other one, query the others"),
    "interleaved": ("hold out every 5th frame, at each of the 5 offsets: "
                    "every frame is a query once"),
}


def protocol_family(protocol: str) -> str:
    """``sparse20`` -> ``sparse``."""
    return protocol.rstrip("0123456789")


def _protocols_in_order(results: Results) -> list[str]:
    seen: list[str] = []
    for r in results("protocols")["rows"]:
        if r["protocol"] not in seen:
            seen.append(r["protocol"])
    return seen


def readme_protocols(results: Results) -> tuple[str, list[str]]:
    """One table of every protocol and recording, index retrieval (the default)."""
    rows = []
    for protocol in _protocols_in_order(results):
        for r in _protocol_rows(results, protocol, "index"):
            neg = ("–" if not r["negatives"]  # (none tried)
                   else f"{r['negatives_accepted']} / {r['negatives']}")
            rows.append([protocol, short_sequence(r["sequence"]).replace("7scenes_", ""),
                         r.get("split", ""), f"{r['localized']} / {r['queries']}",
                         pct(r["within_5cm_5deg"]),
                         cm_deg(r["median_cm"], r["median_deg"]),
                         f"{r['false_accepts']} ({r['worse_5cm_5deg']})",
                         pct(r.get("inside_95")), neg])
    families = []
    for protocol in _protocols_in_order(results):
        fam = protocol_family(protocol)
        if fam not in families:
            families.append(fam)
    label = wrap(" ".join(f"**{fam.capitalize()}**: {PROTOCOL_SPLITS[fam]}." for fam in families))
    header = ["protocol", "recording", "split", "localized", "≤ 5 cm, 5°", "median error",
              "false accepts", "in 95 %", "negatives"]
    return label + "\n\n" + table(header, rows), ["protocols"]


def readme_speed(results: Results) -> tuple[str, list[str]]:
    q = results("query")
    b = {r["jobs"]: r for r in results("build")["rows"]}
    ex = [r for r in results("extract")["rows"] if r["detector"] == "grid"]
    shot = q["oneshot"]
    rows = [
        [f"a query (real frames, {q['map_frames']:,}-frame map)",
         f"{ms(q['default']['median_ms'])} ms (p95 {ms(q['default']['p95_ms'])})",
         f"no numba {ms(q['no_numba']['median_ms'])} ms; exact {ms(q['exact']['median_ms'])} ms"],
        ["`reloc query IMAGE --map MAP.h5`",
         f"{shot['reloc query']['median_s']:.2f} s wall",
         f"`python -c` opening the map: {shot['bare python']['median_s']:.2f} s"],
        ["ORB extraction, one real frame, one core",
         " / ".join(f"{ms(r['median_ms'])} ms" for r in ex),
         " / ".join(short_sequence(r["sequence"]) for r in ex)],
        [f"`reloc build-map --jobs 2`, {b[2]['frames']} fr1_xyz frames",
         f"{b[2]['median_s']:.2f} s", f"`--jobs 1`: {b[1]['median_s']:.2f} s"],
    ]
    return table(["measurement", "median", "compared with"], rows), ["query", "extract", "build"]


def protocols(results: Results) -> tuple[str, list[str]]:
    rows = []
    for protocol in _protocols_in_order(results):
        for r in _protocol_rows(results, protocol, None):
            neg = ("–" if not r["negatives"]  # (none tried)
                   else f"{r['negatives_accepted']} / {r['negatives']}")
            rows.append([protocol, short_sequence(r["sequence"]), r.get("split", ""), r["mode"],
                         str(r["queries"]),
                         str(r["localized"]), pct(r["within_1cm_1deg"]),
                         pct(r["within_2cm_2deg"]), pct(r["within_5cm_5deg"]),
                         cm_deg(r["median_cm"], r["median_deg"]),
                         cm_deg(r["p90_cm"], r["p90_deg"]),
                         f"{r['false_accepts']} ({r['worse_5cm_5deg']})",
                         pct(r.get("inside_95")),
                         pct(r["recall_at_1"]), str(r["ceiling"]), neg,
                         f"{ms(r['latency_median_ms'])} / {ms(r['latency_p95_ms'])}"])
    header = ["protocol", "recording", "split", "retrieval", "queries", "localized",
              "≤ 1 cm, 1°", "≤ 2 cm, 2°", "≤ 5 cm, 5°", "median error", "p90 error",
              "false accepts (> 5 cm/5°)", "in 95 % ellipsoid", "recall@1", "ceiling",
              "negatives accepted", "latency median / p95 ms"]
    return table(header, rows), ["protocols"]


def protocol_maps(results: Results) -> tuple[str, list[str]]:
    seen: dict[tuple[str, str], list[str]] = {}
    for m in results("protocols")["maps"]:
        seen.setdefault((m["protocol"], short_sequence(m["sequence"])), []).append(m["cli"])
    rows = [[p, s, "; ".join(f"`{c}`" for c in clis)] for (p, s), clis in seen.items()]
    return table(["protocol", "recording", "`reloc build-map` options of its map(s)"],
                 rows), ["protocols"]


def ablations(results: Results) -> tuple[str, list[str]]:
    rows = [[r["protocol"], short_sequence(r["sequence"]), r["split"], r["variant"],
             str(r["localized"]), pct(r["within_1cm_1deg"]), pct(r["within_2cm_2deg"]),
             pct(r["within_5cm_5deg"]),
             "–" if r["median_cm"] is None else f"{r['median_cm']:.2f} cm",
             f"{r['false_accepts']} ({r['worse_5cm_5deg']})", pct(r["inside_95"])]
            for r in results("ablations")["rows"]]
    return table(["protocol", "recording", "split", "variant", "localized", "≤ 1 cm, 1°",
                  "≤ 2 cm, 2°", "≤ 5 cm, 5°", "median error", "false accepts (> 5 cm/5°)",
                  "in 95 % ellipsoid"], rows), ["ablations"]


def protocol_ratios(results: Results) -> tuple[str, list[str]]:
    rows = [[r["protocol"], short_sequence(r["sequence"]), ratio(r["ratio"]),
             f"{ratio(r['ci95_low'])} – {ratio(r['ci95_high'])}"]
            for r in results("protocols")["ratios"]]
    return table(["protocol", "recording", "median translation error, index / exact",
                  "95 % paired bootstrap interval"], rows), ["protocols"]


def release(results: Results) -> tuple[str, list[str]]:
    d = results("release")
    err = {(r["sequence"], r["version"]): r for r in d["rows"]}
    rows = []
    for r in d["ratios"]:
        key, unit = (("cm", " cm") if "translation" in r["quantity"] else
                     ("ms", " ms") if "time" in r["quantity"] else ("deg", "°"))
        now = [v for (s, ver), v in err.items() if s == r["sequence"] and ver == "now"][0]
        then = [v for (s, ver), v in err.items() if s == r["sequence"] and ver != "now"][0]
        rows.append([short_sequence(r["sequence"]), r["quantity"],
                     f"{now['median_' + key]:.2f}{unit}", f"{then['median_' + key]:.2f}{unit}",
                     ratio(r["now_over_then"]),
                     f"{ratio(r['ci95_low'])} – {ratio(r['ci95_high'])}"])
    header = ["recording", "quantity", "this version", f"release {d['ref']}", "ratio",
              "95 % paired bootstrap interval"]
    return table(header, rows), ["release"]


def poses(results: Results) -> tuple[str, list[str]]:
    rows = []
    for r in results("poses")["rows"]:
        if r["pose_err_median_cm"] is None:
            traj = "0 (the ground truth)"
        else:
            traj = (f"{r['pose_err_median_cm']:.1f} / {r['pose_err_max_cm']:.1f} cm, "
                    f"max {r['pose_rot_err_max_deg']:.1f}°")
        rows.append([f"`{r['map']}`", f"{r['mapped']} / {r['skipped']}", traj,
                     f"{r['localized']} / {r['queries']}", pct(r["within_2cm_2deg"]),
                     pct(r["within_5cm_5deg"]), cm_deg(r["median_cm"], r["median_deg"])])
    header = ["map posed by", "frames mapped / skipped",
              "trajectory error over the mapped half (median / max)", "localized",
              "≤ 2 cm, 2°", "≤ 5 cm, 5°", "median error"]
    return table(header, rows), ["poses"]


def query(results: Results) -> tuple[str, list[str]]:
    q = results("query")
    labels = [("default", "the default: compiled kernels (numba), 2 threads"),
              ("no_numba", "without numba: faiss scans the lists, numpy the rest"),
              ("exact", "exact retrieval (every map frame matched in full)")]
    rows = []
    for key, label in labels:
        r = q[key]
        rows.append([label, str(r["n"]), str(r["localized"]), ms(r["median_ms"]),
                     ms(r["p95_ms"]), f"{1000 * r['median_trans_err_m']:.2f} mm",
                     f"{r['median_rot_err_deg']:.3f}°"])
    header = ["variant", "queries", "localized", "median ms", "p95 ms", "median trans. error",
              "median rot. error"]
    gap, first, shot = q["answers_default_vs_no_numba"], q["first_query"], q["oneshot"]
    same = "the same" if gap["same_localized_set"] else "different"
    extra = "\n\n" + wrap(
        f"In the same run the default is {q['speedup_over_no_numba']:.2f}× faster than the "
        f"pipeline without numba ({same} localized queries, poses at most "
        f"{gap['max_trans_diff_mm']:.3f} mm / {gap['max_rot_diff_deg']:.4f}° apart) and "
        f"{q['speedup_over_exact']:.0f}× faster than exact retrieval on its "
        f"{q['exact']['n']} queries (default {ms(q['default_same_queries']['median_ms'])} ms "
        f"on those). The first query of a new process took {ms(first['first_ms'])} ms, "
        f"{first['first_over_median']:.2f}× the median of the next 20 "
        f"({ms(first['median_rest_ms'])} ms; the map loads in {first['load_s']:.2f} s, numba's "
        f"kernels included). `reloc query` of one image in a new process: "
        f"{shot['reloc query']['median_s']:.2f} s wall (median of "
        f"{len(shot['bare python']['runs_s'])}; the query "
        f"{ms(shot['reloc query']['query_median_ms'])} ms), "
        f"{shot['ratio']:.2f}× a bare python that imports cv2, numpy, h5py and faiss and opens "
        f"the map ({shot['bare python']['median_s']:.2f} s).")
    return table(header, rows) + extra, ["query"]


def query_stages(results: Results) -> tuple[str, list[str]]:
    q = results("query")
    stages = ["extract", "retrieve", "match", "verify", "pose"]
    rows = [[label] + [ms(q[key]["stage_median_ms"][s]) for s in stages]
            for key, label in [("default", "default"), ("no_numba", "without numba"),
                               ("exact", "exact retrieval")]]
    return table(["median ms per stage"] + stages, rows), ["query"]


def extract(results: Results) -> tuple[str, list[str]]:
    rows = []
    by_seq: dict[str, dict[str, dict[str, Any]]] = {}
    for r in results("extract")["rows"]:
        by_seq.setdefault(r["sequence"], {})[r["detector"]] = r
    for seq, det in by_seq.items():
        for name in ("grid", "opencv"):
            r = det[name]
            rows.append([short_sequence(seq), f"`{name}`", str(r["frames"]), ms(r["median_ms"]),
                         ms(r["p95_ms"]), f"{r['keypoints_median']:.0f}",
                         str(r["keypoints_min"])])
        rows.append([short_sequence(seq), "grid / opencv", "",
                     ratio(det["grid/opencv"]["median_ms"]), "", "", ""])
    header = ["recording", "detector", "frames", "median ms", "p95 ms", "keypoints median",
              "keypoints min"]
    return table(header, rows), ["extract"]


def build(results: Results) -> tuple[str, list[str]]:
    d = results("build")
    rows = [[f"`--jobs {r['jobs']}`", str(r["frames"]), f"{r['median_s']:.2f} s",
             num(r["frames_per_s"]), ratio(r["speedup"]), ratio(r["cores_used"])]
            for r in d["rows"]]
    table_md = table(["build-map", "frames", "median of 3", "frames/s", "speed-up",
                      "cores used"], rows)
    same = "identical" if d["identical"] else "NOT identical"
    return table_md + f"\n\nThe maps of every run are {same} array for array.", ["build"]


def growth(results: Results) -> tuple[str, list[str]]:
    rows = []
    for r in results("growth")["rows"]:
        rows.append([f"{r['frames']:,}", f"{ms(r['query_median_ms'])} / {ms(r['query_p95_ms'])}",
                     r["localized"], str(r["wrong_place"]), str(r["off_5cm5deg"]),
                     f"{r['median_trans_cm']:.2f} cm",
                     f"{r['exact_median_ms'] / 1000:.1f} s ({r['exact_over_index']:.0f}×, "
                     f"{r['exact_localized']})",
                     f"{r['load_s']:.2f} s", f"{ms(r['first_query_ms'])} ms",
                     f"{r['index_s']:.0f} s", f"{r['file_MB']:,.0f} MiB",
                     f"{r['file_KiB_per_frame']:.1f} KiB",
                     f"{r['anon_after_queries_MB']:.0f} MiB",
                     f"{r['peak_anon_build_MB'] / 1024:.2f} / "
                     f"{r['peak_rss_build_MB'] / 1024:.1f} GiB"])
    header = ["map frames", "query median / p95 ms", "localized", "wrong place", "off 5 cm/5°",
              "median trans. error", "exact retrieval (same queries)", "map open",
              "first query", "index build", "file", "per frame", "own memory after queries",
              "build peak, own / resident"]
    return table(header, rows), ["growth"]


def growth_check(results: Results) -> tuple[str, list[str]]:
    c = results("growth")["can_fail_check"]
    rows = [[name.replace("_", " "), str(c[name]["n"]), str(c[name]["wrong_place"]),
             str(c[name]["best_frame_planted"])]
            for name in ("verification_off", "verification_on")]
    return table(["planted copies, queried with", "queries", "counted as wrong place",
                  "best view a planted copy"], rows), ["growth"]


def growth_stages(results: Results) -> tuple[str, list[str]]:
    stages = ["extract", "retrieve", "match", "verify", "pose"]
    rows = [[f"{r['frames']:,}"] + [ms(r["stage_median_ms"][s]) for s in stages]
            for r in results("growth")["rows"]]
    return table(["map frames"] + [f"{s} ms" for s in stages], rows), ["growth"]


def retrieval(results: Results) -> tuple[str, list[str]]:
    rows = []
    for r in results("retrieval")["results"]:
        if r["part"] != "real":
            continue
        rows.append([r["kind"], str(r["nprobe"]) or "–", str(r["threads"]),
                     f"{r['recall@1']:.3f}", f"{r['top5']:.3f}", ms(r["search_ms"]),
                     f"{r['speedup']:.0f}×"])
    header = ["search", "nprobe", "threads", "nearest neighbour found",
              "exact top-5 frames in top 5", "ms per query image", "× exact"]
    return table(header, rows), ["retrieval"]


def serve(results: Results) -> tuple[str, list[str]]:
    s = results("serve")
    rows = []
    for r in s["levels"]:
        rows.append([str(r["clients"]), str(r["answers"]), num(r["throughput_qps"]),
                     num(r["ideal_qps"]), pct(r["of_ideal"]), f"{r['p50_ms']:.0f}",
                     f"{r['p95_ms']:.0f}", f"{r['p99_ms']:.0f}", ratio(r["p95_over_p50"]),
                     str(r["errors"]), str(r["wrong"]), ratio(r["server_cores"]),
                     f"{r['client_cores']:.3f}"])
    header = ["clients", "answers", "queries/s", "ideal queries/s", "of ideal", "p50 ms",
              "p95 ms", "p99 ms", "p95 / p50", "errors", "wrong", "server cores",
              "client cores"]
    t = table(header, rows)
    t += "\n\n" + wrap(
        f"Ideal: the single client's {num(s['levels'][0]['throughput_qps'])} queries/s times "
        f"min(clients, {s['workers']} workers, {s['usable_cores']} usable cores).")
    return t, ["serve"]


def serve_latency(results: Results) -> tuple[str, list[str]]:
    s = results("serve")
    lat = s["latency_1_client"]
    lib, default = lat["in_process"], lat["in_process_default"]
    rows = [["one client over HTTP (`ServiceClient`)", ms(lat["client_p50_ms"])],
            ["its query in the server's worker (the answers' `timings_ms.total`)",
             ms(lat["server_pipeline_p50_ms"])],
            ["decoding the PNG (timed in the benchmark's process)", ms(lib["decode_p50_ms"])],
            ["encoding the JSON answer (timed in the benchmark's process)",
             ms(lib["encode_p50_ms"])],
            ["HTTP, the form and the pipe to the worker and back (the rest)",
             ms(lat["http_p50_ms"])],
            [f"the query in the benchmark's process, {lib['threads']} thread (as a worker)",
             ms(lib["localize_p50_ms"])],
            [f"the query in the benchmark's process, default config ({default['threads']} "
             "threads, as bench_query)", ms(default["localize_p50_ms"])]]
    return table(["p50 of one query, same frames, same run", "ms"], rows), ["serve"]


def serve_memory(results: Results) -> tuple[str, list[str]]:
    s = results("serve")
    mib = 2 ** 20
    rows = [[label, f"{s[key]['pss'] / mib:.0f} MiB", f"{s[key]['rss'] / mib:.0f} MiB"]
            for key, label in [("server_memory_loaded_bytes", "map loaded"),
                               ("server_memory_start_bytes", "after the warm-up"),
                               ("server_memory_end_bytes", "at the end")]]
    rows.append(["growth from the warm-up to the end", pct(s["server_pss_growth"]),
                 pct(s["server_rss_growth"])])
    b = s["baseline_reloc_query"]
    t = table([f"server memory, {s['server_processes']} processes", "PSS", "RSS"], rows)
    if b is None:  # bench_serve --no-baseline
        return t, ["serve"]
    t += "\n\n" + wrap(
        f"Baseline in the same run: `reloc query --jobs {b['jobs']} --json` on the same "
        f"{b['images']} images answers {num(b['throughput_qps'])} queries/s end to end, "
        f"{num(b['throughput_without_startup_qps'])} without its start-up "
        f"({b['one_image_wall_s']:.1f} s for one image).")
    return t, ["serve"]


def distributed_build(results: Results) -> tuple[str, list[str]]:
    d = results("distributed")
    rows = [[f"`{r['build']}`", str(r["frames"]), f"{r['median_s']:.2f} s", num(r["frames_per_s"]),
             ratio(r["overhead_ratio"]), ratio(r["overhead_ratio_with_startup"])]
            for r in d["build"]]
    t = table(["build", "frames", "median of 3", "frames/s", "time / `--jobs 2`",
               "with the cluster's start-up"], rows)
    same = "identical" if d["identical"] else "NOT identical"
    return t + (f"\n\nCluster start-up: {d['cluster_startup_s']:.2f} s. The maps are {same}."), \
        ["distributed"]


def distributed_query(results: Results) -> tuple[str, list[str]]:
    rows = []
    for r in results("distributed")["query"]:
        per = r["retrieve_per_shard_ms"]
        rows.append([r["map"], f"{r['localized']} / {r['queries']}", ms(r["median_ms"]),
                     ms(r["p95_ms"]), ms(r["retrieve_ms"]), "–" if per is None else ms(per)])
    return table(["map", "localized", "median ms", "p95 ms", "retrieval ms (all shards)",
                  "retrieval ms per shard"], rows), ["distributed"]


def scaling_costs(results: Results) -> tuple[str, list[str]]:
    g = {r["frames"]: r for r in results("growth")["rows"]}
    big = g[max(g)]
    b = {r["jobs"]: r for r in results("build")["rows"]}
    dist = {r["build"]: r for r in results("distributed")["build"]}
    dq = results("distributed")["query"]
    sizes = sorted(g)
    size_names = " / ".join(f"10^{len(str(n)) - 1}" for n in sizes)
    cluster = [r for k, r in dist.items() if k != "--jobs 2"][0]
    rows = [
        ["ORB extraction + depth + 3D points",
         f"{1000 * results('growth')['real_s_per_frame']:.1f} ms per frame per core "
         "(real fr1 frames)",
         "`growth.json` `real_s_per_frame`"],
        ["whole build, `--jobs 1` / `--jobs 2`",
         f"{num(b[1]['frames_per_s'])} / {num(b[2]['frames_per_s'])} frames/s "
         f"({b[1]['frames']} frames)", "`build.json`"],
        [f"Dask `{cluster['build']}` build against `--jobs 2`",
         f"{ratio(cluster['overhead_ratio'])} without the cluster's start-up, "
         f"{ratio(cluster['overhead_ratio_with_startup'])} with it", "`distributed.json` `build`"],
        ["map file", " / ".join(f"{g[n]['file_KiB_per_frame']:.1f}" for n in sizes)
         + f" KiB per frame at {size_names} frames ({big['file_MB'] / 1024:.1f} GiB at "
         f"{big['frames']:,})", "`growth.json` `file_KiB_per_frame`, `file_MB`"],
        ["own (anonymous) memory after opening", " / ".join(
            f"{g[n]['anon_after_load_MB']:.0f}" for n in sizes) + f" MiB at {size_names} frames",
         "`growth.json` `anon_after_load_MB`"],
        [f"resident memory of a {big['frames']:,}-frame map after the queries",
         f"{big['rss_after_queries_MB'] / 1024:.1f} GiB (file pages the queries touched) of which "
         f"{big['anon_after_queries_MB']:.0f} MiB its own",
         "`growth.json` `rss_after_queries_MB`, `anon_after_queries_MB`"],
        ["opening a map / its first query",
         " / ".join(f"{g[n]['load_s']:.2f}" for n in sizes) + " s; "
         + " / ".join(f"{g[n]['first_query_ms']:.0f}" for n in sizes) + f" ms at {size_names}",
         "`growth.json` `load_s`, `first_query_ms`"],
        ["index build (train on a sample, assign per chunk)",
         " / ".join(f"{g[n]['index_s']:.0f}" for n in sizes) + f" s at {size_names}",
         "`growth.json` `index_s`"],
        ["build peak memory, own / resident",
         " / ".join(f"{g[n]['peak_anon_build_MB'] / 1024:.2f}" for n in sizes) + " GiB own, "
         + " / ".join(f"{g[n]['peak_rss_build_MB'] / 1024:.1f}" for n in sizes)
         + f" GiB resident at {size_names}",
         "`growth.json` `peak_anon_build_MB`, `peak_rss_build_MB`"],
        ["query median, one map", " / ".join(f"{ms(g[n]['query_median_ms'])}" for n in sizes)
         + f" ms at {size_names}", "`growth.json` `query_median_ms`"],
        ["extract + retrieve per query (the index search overlaps the extraction)", " / ".join(
            ms(g[n]["stage_median_ms"]["extract"] + g[n]["stage_median_ms"]["retrieve"])
            for n in sizes) + f" ms at {size_names}", "`growth.json` `stage_median_ms`"],
        ["verify + pose per query", " / ".join(
            ms(g[n]["stage_median_ms"]["verify"] + g[n]["stage_median_ms"]["pose"])
            for n in sizes) + f" ms at {size_names}", "`growth.json` `stage_median_ms`"],
        ["query median: " + " / ".join(r["map"] for r in dq),
         " / ".join(ms(r["median_ms"]) for r in dq)
         + f" ms ({dq[0]['queries']} queries)", "`distributed.json` `query`"],
    ]
    return table(["cost", "value", "field"], rows), ["growth", "build", "distributed"]


EXAMPLE_REPORT = "docs/fr1_summary.json"


def example_report(results: Results) -> tuple[str, list[str]]:
    """The example report's summary.json: the protocol's figures and the seed paper's."""
    d = results(EXAMPLE_REPORT)
    w, neg = d["within"], d["negatives"]
    rows = [
        ["queries / localized / false accepts",
         f"{d['n_queries']} / {d['n_localized']} / {d['n_false_accepts']}"],
        ["within 1 cm/1°, 2 cm/2°, 5 cm/5°",
         ", ".join(pct(w[k]) for k in ("1cm_1deg", "2cm_2deg", "5cm_5deg"))],
        ["translation error median / p90 / max", " / ".join(
            f"{100 * d['trans_err_m'][k]:.2f}" for k in ("median", "p90", "max")) + " cm"],
        ["rotation error median / p90 / max", " / ".join(
            f"{d['rot_err_deg'][k]:.2f}" for k in ("median", "p90", "max")) + "°"],
        ["recall@1", pct(d["recall_at_1"])],
        ["nearest mapped view (median)", f"{100 * d['nearest_view_m']['median']:.2f} cm"],
        ["θ, query to best view (median)", f"{d['theta_deg']['median']:.2f}°"],
        ["homography / essential-matrix rotation error (median)",
         f"{d['homography_rot_err_deg']['median']:.2f}° / "
         f"{d['essential_rot_err_deg']['median']:.2f}°"],
        ["distance-to-scene error (median)", f"{100 * d['distance_err_m']['median']:.2f} cm"],
        ["negatives accepted", f"{neg['n_accepted']} of {neg['n']}"],
        ["latency median / p95", f"{ms(d['latency_ms']['median'])} / "
         f"{ms(d['latency_ms']['p95'])} ms"],
    ]
    return table(["summary.json", "value"], rows), [EXAMPLE_REPORT]


def libraries(results: Results) -> tuple[str, list[str]]:
    lib = results("libraries")
    w = lib["whole_query_speedup_of_ours"]
    scan, rad, pose = lib["list_scan"], lib["radius_search"], lib["pose"]
    ck = lib["checksums"]["methods"]
    fr1, fr3 = "fr1_xyz", "fr3_teddy"

    def both(key: str) -> str:
        return f"{w[fr1][key]:.2f}× / {w[fr3][key]:.2f}×"

    sm, rm = scan["ms_per_query"], rad["ms_per_call_median"]
    fm = pose["refine"]["ms_per_call_median"]
    spatial = "scipy.spatial, on top of reloc query's imports"

    def first(d: dict, prefix: str) -> float:
        return next(v for k, v in d.items() if k.startswith(prefix))

    rows = [
        ["inverted-list scan (numba) / faiss `IndexBinaryIVF`",
         f"{first(sm, 'scan only: reloc numba ivf_scan, 1'):.1f} / "
         f"{first(sm, 'scan only: faiss search_preassigned, 1'):.1f} ms per query",
         both("list scan: numba ivf_scan over faiss (numba elsewhere)"),
         "kept: scans the map's lists in place; faiss needs its own copy "
         f"({scan['faiss_owning_lists']['s_per_1e8_descriptors_extrapolated']:.0f} s per 10^8 "
         "descriptors), which breaks the 10^5-frame open time; without numba faiss scans a copy"],
        ["search by projection (numba) / numpy + `cKDTree`", "",
         both("projection search: numba kernel over numpy + cKDTree"), "kept"],
        ["radius search `_BandTable` / `cKDTree.query_ball_point` (no numba)",
         f"{first(rm, 'reloc _BandTable'):.1f} / {first(rm, 'cKDTree.query_ball_point, 1'):.1f} "
         "ms per call", both("no numba: _BandTable over cKDTree"),
         "kept (cKDTree is the tests' oracle; `scipy.spatial` costs a one-shot query "
         f"{lib['import_cost'][spatial]['added_s']:.2f} s of imports)"],
        ["PnP's least-squares step (Gauss-Newton) / `cv2.solvePnPRefineLM`", "", "",
         "replaced by OpenCV (the same pose to 0.001 mm, faster)"],
        ["robust pose refinement (Huber, noise model; numba / numpy twin) / OpenCV LM, "
         "PoseLib",
         f"{first(fm, 'reloc refine_pose (Huber'):.2f} / "
         f"{first(fm, 'reloc refine_pose (numpy'):.2f} / {first(fm, 'OpenCV'):.2f} / "
         f"{first(fm, 'PoseLib'):.2f} ms per call",
         both("PnP/refine: reloc's GN over OpenCV (numba elsewhere)") + " (OpenCV), "
         + both("PnP/refine: reloc's GN over PoseLib (numba elsewhere)") + " (PoseLib)",
         "kept, compiled: neither library weighs a residual by its own 2 × 2 covariance (the "
         "map point's depth noise; they ignore it here), and the covariance needs our "
         "Jacobian anyway. Under 1.2× end to end, but the 30 ms query target holds only "
         "with it"],
        ["block checksum mul64-v1 / xxh3-64 / crc32c",
         f"{ck['mul64-v1, numba']['MB_per_s']:,.0f} / "
         f"{ck['xxh3_64 per block (seed = block)']['MB_per_s']:,.0f} / "
         f"{ck['crc32c per block (google-crc32c, c)']['MB_per_s']:,.0f} MB/s", "",
         "kept: the format of every stored map; costs nothing per query"],
    ]
    header = ["our code / the library", "per call", "whole query, library / ours (fr1 / fr3)",
              "verdict"]
    scipy_s = lib["import_cost"]["scipy.spatial.transform, on top of reloc query's imports"]
    extra = "\n\n" + wrap(
        "Quaternion and rotation conversions equal scipy's `Rotation` to rounding (bitwise "
        "for quaternion to matrix, near 180° included) and stay ours: scipy.spatial.transform "
        f"adds {scipy_s['added_s']:.2f} s to a one-shot query's imports. numba as a whole: "
        f"the query is {both('numba everywhere over the best no-numba path')} faster with it "
        "than on the best path without it.")
    return table(header, rows) + extra, ["libraries"]


def track(results: Results) -> tuple[str, list[str]]:
    tr = results("track")
    rows = []
    for name, r in tr["recordings"].items():
        one, two = r["one_core"], r["two_cores"]
        reloc = one["relocalization_ms"]
        for label, d in (("OpenCV's (default)", {
                "posed_rate": one["posed_rate"], "ate_rmse_m": one["ate_rmse_m"],
                "n_off_10cm_10deg": one["n_off_10cm_10deg"],
                "tracked_ms_median": one["tracked_ms"]["median"],
                "extract_median": one["tracked_ms"]["extract_median"], "ratio": one["ratio"]}),
                ("the map's (grid)", one["map_detector"])):
            first = label.startswith("OpenCV")
            rows.append([
                name if first else "", label, str(one["n_frames"]), pct(d["posed_rate"]),
                f"{d['ate_rmse_m'] * 100:.2f} cm", str(d["n_off_10cm_10deg"]),
                f"{ms(d['tracked_ms_median'])} ({ms(d['extract_median'])})",
                ms(reloc["median"]) if first else "", ratio(d["ratio"]),
                (f"{two['track_frames_per_s']:.1f} / "
                 f"{two['relocalization_only_frames_per_s']:.1f}") if first else ""])
    header = ["recording", "detector of tracked frames", "frames", "posed",
              "ATE (RMSE, no alignment)", "off > 10 cm / 10°",
              "tracked frame, median ms (ORB extraction)", "relocalization, median ms",
              "tracked / relocalization", "frames/s, 2 cores: track / relocalization only"]
    return table(header, rows), ["track"]


TABLES: dict[str, Callable[[Results], tuple[str, list[str]]]] = {
    "readme-protocols": readme_protocols,
    "readme-speed": readme_speed,
    "protocols": protocols,
    "protocol-maps": protocol_maps,
    "protocol-ratios": protocol_ratios,
    "ablations": ablations,
    "release": release,
    "poses": poses,
    "query": query,
    "query-stages": query_stages,
    "libraries": libraries,
    "extract": extract,
    "build": build,
    "growth": growth,
    "growth-check": growth_check,
    "growth-stages": growth_stages,
    "retrieval": retrieval,
    "serve": serve,
    "serve-latency": serve_latency,
    "serve-memory": serve_memory,
    "distributed-build": distributed_build,
    "distributed-query": distributed_query,
    "scaling-costs": scaling_costs,
    "example-report": example_report,
    "track": track,
}


# ---------------------------------------------------------------------------- regions

def results_loader(results_dir: Path = RESULTS_DIR) -> Results:
    cache: dict[str, dict[str, Any]] = {}

    def load(name: str) -> dict[str, Any]:
        if name not in cache:
            path = REPO_DIR / name if "/" in name else results_dir / f"{name}.json"
            cache[name] = json.loads(path.read_text(encoding="utf-8"))
        return cache[name]
    return load


def render(name: str, doc: Path, results: Results | None = None) -> str:
    """The body of region ``name`` in the markdown file ``doc`` (table + source line)."""
    if name not in TABLES:
        raise KeyError(f"{doc}: unknown table {name!r} (known: {', '.join(TABLES)})")
    results = results or results_loader()
    md, sources = TABLES[name](results)
    return f"{md}\n\n{source_line(results, sources, doc)}\n"


def rewrite(text: str, doc: Path, results: Results | None = None) -> str:
    """``text`` with every table region regenerated."""
    results = results or results_loader()
    return REGION.sub(lambda m: m.group(1) + render(m.group("name"), doc, results) + m.group(4),
                      text)


def doc_files(repo: Path = REPO_DIR) -> list[Path]:
    files: list[Path] = []
    for pattern in DOC_FILES:
        files += sorted(repo.glob(pattern))
    return files


def regions(text: str) -> list[str]:
    return [m.group("name") for m in REGION.finditer(text)]


def check(results: Results | None = None) -> list[str]:
    """The regions whose text differs from what the results give, as ``file: table``."""
    results = results or results_loader()
    stale = []
    for doc in doc_files():
        text = doc.read_text(encoding="utf-8")
        for m in REGION.finditer(text):
            where = f"{doc.relative_to(REPO_DIR)}: {m.group('name')}"
            try:
                body = render(m.group("name"), doc, results)
            except KeyError as exc:  # a table that reads a field its JSON lacks
                stale.append(f"{where} (the results lack {exc}: rerun the benchmark)")
                continue
            if m.group("body") != body:
                stale.append(where)
    return stale


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--check", action="store_true", help="exit 1 when a table is stale")
    group.add_argument("--write", action="store_true", help="regenerate every table")
    args = ap.parse_args(argv)
    if args.check:
        stale = check()
        for line in stale:
            print(f"stale table: {line} (run python -m benchmarks.doc_tables --write)")
        return 1 if stale else 0
    results = results_loader()
    for doc in doc_files():
        text = doc.read_text(encoding="utf-8")
        new = rewrite(text, doc, results)
        if new != text:
            doc.write_text(new, encoding="utf-8")
            print(f"rewrote {doc.relative_to(REPO_DIR)}: {', '.join(regions(text))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
