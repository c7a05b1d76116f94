#!/usr/bin/env python3
"""Writes the generated blocks of docs/performance.md from the Google Benchmark JSON files of one
`scripts/bench` run (RAW_DIR/bench_*.json) and its machine facts (RAW_DIR/machine.json):

  <!-- generated:machine -->   the machine, build and load the figures were measured on
  <!-- generated:summary -->   every target with its measured figure and met / missed, computed
  <!-- generated:peers -->     semservo beside its peer, same process and input (BM_Peer_* rows)
  <!-- generated:kernels -->   bench_kernels_sizes as a kernel x size table of CPU times
  <!-- results:NAME -->       the raw table of program NAME (CPU and wall time, every counter)

Each block lies between `<!-- X -->` and `<!-- /X -->`; the prose around the blocks is kept. A
raw block missing from the document is appended as a new `## NAME` section. Every figure comes
from the JSON; none is typed here except the targets themselves.

Usage: bench_to_md.py RAW_DIR DOC"""
import glob
import json
import math
import os
import re
import sys

# The targets, one a line: program | benchmark | quantity comparison limit unit | what. The
# benchmark is its name without Google Benchmark's suffixes (/iterations:N, /real_time,
# /process_time, /manual_time); the quantity is a counter, or "cpu" / "wall" (the row's time in ms).
TARGET_TABLE = """
bench_registration | BM_Orb_PerFrame/512 | cpu <= 10 ms | ORB similarity per frame, reference cached, 512x512, CPU
bench_registration | BM_Orb_PerFrame_Homography/512 | cpu <= 10 ms | ORB homography per frame, reference cached, 512x512, CPU
bench_registration | BM_LogPolar_RotationPairs | cpu <= 10 ms | log-polar rotation per frame, 512x512, CPU
bench_registration | BM_LogPolar_RotationPairs | max_rot_err_deg <= 0.005 deg | log-polar rotation, worst error on the rotation pairs
bench_registration | BM_PhaseCorrelation_PerFrame/512 | cpu <= 2.5 ms | phase correlation per frame, 512x512, CPU
bench_registration | BM_Peer_PhaseCorrelation/512/1 | ratio_cpu >= 5 x | phase correlation vs cv::phaseCorrelate + Hann, same run, CPU ratio
bench_registration | BM_Peer_PhaseCorrelation/512/0 | ratio_cpu >= 5 x | phase correlation vs cv::phaseCorrelate, no window, same run, CPU ratio
bench_registration | BM_CorrectionWarp_Translation/512 | cpu <= 2 ms | correction warp, translation, 512x512, CPU
bench_registration | BM_CorrectionWarp_Homography/512 | cpu <= 2 ms | correction warp, homography, 512x512, CPU
bench_quality | BM_SnrMedian/5 | cpu <= 1.5 ms | median-5 SNR, 512x512 8-bit, CPU
bench_quality | BM_Sharpness/5/512/8 | cpu <= 0.15 ms | normalised variance, 512x512 8-bit, CPU
bench_streaming | BM_StreamCapacity/512/512/8/4000 | capacity_fps >= 4000 frames/s | streaming capacity, 512x512 8-bit, no drop
bench_streaming | BM_StreamCapacity/4096/4096/16/200 | capacity_GBps >= 1 GB/s | streaming capacity, 4096x4096 16-bit, no drop
bench_streaming | BM_StreamCapacity/4096/4096/16/200 | frames >= 200 frames | ... over at least 200 frames
bench_streaming | BM_StreamCapacity/4096/4096/16/200 | drops <= 0 frames | ... with no drop
bench_streaming | BM_Stream/512/512/8/2000 | p99_ms < 2 ms | streaming latency p99, 512x512 8-bit, 2000 frames/s offered
bench_sim | BM_render_gold_on_carbon/512 | cpu_ms <= 8 ms | simulator render, gold on carbon 512x512, process CPU
bench_sim | BM_render_chessboard/512 | cpu_ms <= 8 ms | simulator render, chessboard 512x512, process CPU
bench_sim | BM_render_gold_on_carbon/2048 | cpu_ms <= 120 ms | simulator render, gold on carbon 2048x2048, process CPU
bench_sim | BM_render_chessboard/2048 | cpu_ms <= 120 ms | simulator render, chessboard 2048x2048, process CPU
bench_loop | BM_LoopLatency_ScanEndToCommand/512 | p99_ms <= 5 ms | closed loop, frame scanned -> command on the serial line, 512x512, p99
"""


def targets():
    """(what, program, benchmark, quantity, comparison, limit, unit) for each line above."""
    out = []
    for line in TARGET_TABLE.strip().splitlines():
        prog, bench, cond, what = (x.strip() for x in line.split("|"))
        q, op, limit, unit = cond.split(" ", 3)
        out.append((what, prog, bench, q, op, float(limit), unit))
    return out


SUFFIX = re.compile(r"/(iterations:\d+|real_time|process_time|manual_time|min_time:[\d.]+)")
TO_MS = {"ns": 1e-6, "us": 1e-3, "ms": 1.0, "s": 1e3}
SKIP = {"name", "run_name", "run_type", "repetitions", "repetition_index", "threads",
        "iterations", "real_time", "cpu_time", "time_unit", "family_index",
        "per_family_instance_index", "aggregate_name", "error_occurred", "error_message", "label"}


def base_name(name):
    return SUFFIX.sub("", name)


def fmt(v):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)
    if isinstance(v, int) or float(v).is_integer() and abs(v) < 1e6:
        return str(int(v))
    if abs(v) >= 1e6:
        return f"{v:.3g}"
    if abs(v) >= 100:
        return f"{v:.0f}"
    return f"{v:.3g}"


def cell(text):
    return str(text).replace("|", "; ")


def load(raw):
    runs = {}
    for path in sorted(glob.glob(os.path.join(raw, "bench_*.json"))):
        name = os.path.splitext(os.path.basename(path))[0]
        try:
            runs[name] = json.load(open(path))
        except (OSError, ValueError) as e:
            print(f"bench_to_md: {path}: {e}", file=sys.stderr)
    return runs


def rows(run):
    """name -> the benchmark's JSON entry (aggregates other than the mean are left out)."""
    out = {}
    for b in run.get("benchmarks", []):
        if b.get("run_type") == "aggregate" and b.get("aggregate_name") not in ("mean", "median"):
            continue
        out[base_name(b["name"])] = b
    return out


def quantity(b, q):
    if b is None or b.get("error_occurred"):
        return None
    if q in ("cpu", "wall"):
        t = b.get("cpu_time" if q == "cpu" else "real_time")
        return None if t is None else t * TO_MS.get(b.get("time_unit", "ns"), 1e-6)
    v = b.get(q)
    return v if isinstance(v, (int, float)) and math.isfinite(v) else None


def run_date(run):
    return run.get("context", {}).get("date", "?")


def machine_block(facts, runs):
    f = facts
    lines = [
        f"Measured by `./run bench` (`scripts/bench BUILD_DIR`), {f.get('date_start', '?')} to "
        f"{f.get('date_end', '?')}, git commit `{f.get('commit', '?')}`.", "",
        "| fact | value |", "|---|---|",
        f"| CPU | {cell(f.get('cpu_model', '?'))} |",
        f"| cores (online) | {f.get('cores', '?')} |",
        f"| load average (1, 5, 15 min) before the run | {f.get('load_before', '?')} |",
        f"| load average after the run | {f.get('load_after', '?')} |",
        f"| build type (CMakeCache.txt) | {f.get('build_type', '?')} |",
        f"| compiler | {cell(f.get('compiler', '?'))} |",
        f"| benchmark settings | {cell(f.get('bench_args', '') or 'defaults')} |",
    ]
    worst = 0.0
    for name, run in sorted(runs.items()):
        ctx = run.get("context", {})
        la = ", ".join(f"{x:.2f}" for x in ctx.get("load_avg", []))
        worst = max([worst] + ctx.get("load_avg", [])[:1])
        lines.append(f"| {name}: started, load average at its start | {run_date(run)}, {la} |")
    for key in ("load_before", "load_after"):
        try:
            worst = max(worst, float(str(f.get(key, "0")).split()[0]))
        except ValueError:
            pass
    cores = f.get("cores") or 1
    lines.append("")
    if worst > cores:
        lines.append(f"**This run was measured on a loaded machine**: the 1-minute load average "
                     f"reached {worst:.1f} on {cores} cores (other builds and test suites ran "
                     f"beside it). Wall times are inflated several-fold, CPU times less (caches "
                     f"and memory bandwidth are shared); a target missed here may be met on a "
                     f"quiet machine, so re-run `./run bench` there before judging one.")
    else:
        lines.append(f"The 1-minute load average stayed at or below the core count ({worst:.1f} "
                     f"on {cores} cores) during the run.")
    return "\n".join(lines)


def verdict(v, op, limit):
    ok = {"<=": v <= limit, "<": v < limit, ">=": v >= limit, ">": v > limit}[op]
    return "met" if ok else "**missed**"


def summary_block(runs):
    table = {name: rows(run) for name, run in runs.items()}
    lines = ["| target | limit | measured | verdict | row (program) |", "|---|---|---|---|---|"]
    met = missed = 0
    for what, prog, bench, q, op, limit, unit in targets():
        b = table.get(prog, {}).get(bench)
        v = quantity(b, q)
        if v is None:
            why = "not run" if b is None else b.get("error_message", "no such figure")
            lines.append(f"| {what} | {op} {fmt(limit)} {unit} | not measured ({cell(why)}) | "
                         f"**missed** | `{bench}` ({prog}) |")
            missed += 1
            continue
        vd = verdict(v, op, limit)
        met += vd == "met"
        missed += vd != "met"
        lines.append(f"| {what} | {op} {fmt(limit)} {unit} | {fmt(v)} {unit} | {vd} | "
                     f"`{bench}` {q} ({prog}) |")
    lines += ["", f"{met} met, {missed} missed of {met + missed}."]
    return "\n".join(lines)


def peers_block(runs):
    lines = ["| semservo | peer | semservo CPU (ms) | peer CPU (ms) | CPU ratio peer/semservo | "
             "semservo wall (ms) | peer wall (ms) | wall ratio | accuracy semservo | "
             "accuracy peer | accuracy measure | row |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for prog, run in sorted(runs.items()):
        for name, b in rows(run).items():
            if not name.startswith("BM_Peer_"):
                continue
            parts = (b.get("label", "") + "||").split("|")
            if b.get("error_occurred"):
                lines.append(f"| {cell(parts[0] or name)} | {cell(parts[1])} | not measured: "
                             f"{cell(b.get('error_message', ''))} | | | | | | | | | `{name}` |")
                continue
            c = [fmt(b.get(k, float("nan"))) for k in
                 ("ours_cpu_ms", "peer_cpu_ms", "ratio_cpu", "ours_wall_ms", "peer_wall_ms",
                  "ratio_wall", "ours_err", "peer_err")]
            lines.append(f"| {cell(parts[0])} | {cell(parts[1])} | " + " | ".join(c) +
                         f" | {cell(parts[2])} | `{name}` ({prog}) |")
    return "\n".join(lines)


def sizes_block(runs):
    """bench_kernels_sizes as one table: a kernel a row, its CPU time (ms) at each size."""
    run = runs.get("bench_kernels_sizes")
    if run is None:
        return "(bench_kernels_sizes was not run)"
    table, sizes = {}, []
    for name, b in rows(run).items():
        head, _, size = name.rpartition("/")
        if not size.isdigit():
            continue
        kernel = head + (f" ({b['label']})" if b.get("label") else "")
        v = quantity(b, "cpu")
        table.setdefault(kernel, {})[int(size)] = "error" if v is None else fmt(v)
        if int(size) not in sizes:
            sizes.append(int(size))
    sizes.sort()
    lines = ["| kernel, CPU (ms) | " + " | ".join(f"{n}x{n}" for n in sizes) + " |",
             "|---|" + "---|" * len(sizes)]
    for kernel, by in table.items():
        lines.append(f"| {cell(kernel)} | " + " | ".join(by.get(n, "") for n in sizes) + " |")
    return "\n".join(lines)


def raw_block(name, run):
    ctx = run.get("context", {})
    bench = run.get("benchmarks", [])
    keys = []
    for b in bench:
        for k, v in b.items():
            if k not in SKIP and isinstance(v, (int, float)) and k not in keys:
                keys.append(k)
    lines = [f"Command: `scripts/bench BUILD_DIR --only {name}` (or `BUILD_DIR/tools/bench/{name}`);"
             f" started {ctx.get('date', '?')}, load average "
             f"{', '.join(f'{x:.2f}' for x in ctx.get('load_avg', []))}. CPU = the benchmark "
             f"thread's CPU time per iteration (process CPU for rows named `process_time`), wall "
             f"= real time per iteration.", "",
             "| benchmark | iterations | CPU | wall | " + " | ".join(keys) + " | label |",
             "|---|---|---|---|" + "---|" * len(keys) + "---|"]
    for b in bench:
        if b.get("error_occurred"):
            lines.append(f"| {b['name']} | error: {cell(b.get('error_message', ''))} |")
            continue
        unit = b.get("time_unit", "")
        cells = [fmt(b[k]) if k in b else "" for k in keys]
        label = "" if b["name"].startswith("BM_Peer_") else cell(b.get("label", ""))
        lines.append(f"| {b['name']} | {b.get('iterations', 0)} | {fmt(b.get('cpu_time', 0))} "
                     f"{unit} | {fmt(b.get('real_time', 0))} {unit} | " + " | ".join(cells) +
                     f" | {label} |")
    return "\n".join(lines)


def put(text, marker, body, heading):
    begin, end = f"<!-- {marker} -->", f"<!-- /{marker} -->"
    block = begin + "\n" + body + "\n" + end
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pat.search(text):
        return pat.sub(lambda _: block, text)
    return text.rstrip("\n") + f"\n\n## {heading}\n\n" + block + "\n"


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    raw, doc = sys.argv[1:3]
    runs = load(raw)
    try:
        facts = json.load(open(os.path.join(raw, "machine.json")))
    except (OSError, ValueError):
        facts = {}
    try:
        text = open(doc).read()
    except FileNotFoundError:
        text = "# Performance\n"
    text = put(text, "generated:machine", machine_block(facts, runs), "Machine")
    text = put(text, "generated:summary", summary_block(runs), "Targets")
    text = put(text, "generated:peers", peers_block(runs), "Beside the peers")
    text = put(text, "generated:kernels", sizes_block(runs), "Kernels at 512 to 4096")
    for name, run in sorted(runs.items()):
        text = put(text, f"results:{name}", raw_block(name, run), name)
    # A program with a block but no JSON (it crashed, or is gone): no figure of an earlier run.
    for name in set(re.findall(r"<!-- results:(bench_\w+) -->", text)) - set(runs):
        text = put(text, f"results:{name}", f"Not measured in the run of "
                   f"{facts.get('date_start', '?')}: `{name}` wrote no results.", name)
    open(doc, "w").write(text)


if __name__ == "__main__":
    main()
