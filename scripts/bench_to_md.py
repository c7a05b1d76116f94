#!/usr/bin/env python3
"""Puts one Google Benchmark JSON result into docs/performance.md between the markers
`<!-- results:NAME -->` and `<!-- /results:NAME -->` (prose around them is kept), or appends a
new `## NAME` section with those markers. Every other section is left alone."""
import json
import re
import sys

src, name, doc = sys.argv[1:4]
r = json.load(open(src))
ctx = r.get("context", {})
skip = {"name", "run_name", "run_type", "repetitions", "repetition_index", "threads", "iterations",
        "real_time", "cpu_time", "time_unit", "family_index", "per_family_instance_index", "aggregate_name"}
rows = []
keys = []
for b in r.get("benchmarks", []):
    extra = {k: v for k, v in b.items() if k not in skip and isinstance(v, (int, float))}
    for k in extra:
        if k not in keys:
            keys.append(k)
    rows.append((b["name"], b.get("iterations", 0), b.get("real_time", 0), b.get("time_unit", ""), extra,
                 b.get("error_message")))


def fmt(v):
    if isinstance(v, float):
        if abs(v) >= 1e6:
            return f"{v:.3g}"
        if abs(v) >= 100:
            return f"{v:.0f}"
        return f"{v:.3g}"
    return str(v)


lines = [f"Command: `scripts/bench BUILD_DIR --only {name}` (or `build/tools/bench/{name}`); "
         f"measured {ctx.get('date', '?')} on {ctx.get('num_cpus', '?')} CPUs at "
         f"{ctx.get('mhz_per_cpu', '?')} MHz (semservo Release build), "
         f"load average {', '.join(f'{x:.1f}' for x in ctx.get('load_avg', []))}.", "",
         "| benchmark | iterations | time/iter | " + " | ".join(keys) + " |",
         "|---|---|---|" + "---|" * len(keys)]
for n, it, t, unit, extra, err in rows:
    if err:
        lines.append(f"| {n} | error: {err} |")
        continue
    cells = [fmt(extra[k]) if k in extra else "" for k in keys]
    lines.append(f"| {n} | {it} | {fmt(t)} {unit} | " + " | ".join(cells) + " |")
begin, end = f"<!-- results:{name} -->", f"<!-- /results:{name} -->"
block = begin + "\n" + "\n".join(lines) + "\n" + end

try:
    text = open(doc).read()
except FileNotFoundError:
    text = "# Performance\n\nEach section is written by `scripts/bench` from one benchmark program.\n\n"
pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
if pat.search(text):
    text = pat.sub(lambda _: block, text)
else:
    text = text.rstrip("\n") + f"\n\n## {name}\n\n" + block + "\n"
open(doc, "w").write(text)
