#!/usr/bin/env python3
"""scripts/bench_to_md.py computes what it writes: a target is met or missed from the figure in
the JSON (a row that errored or is absent is missed, "not measured"), a peer row shows its two
times, their ratio and both accuracies, and the prose around the blocks is kept.

usage: test_bench_to_md.py OUT_DIR    Exits 1 on any failure.
"""
import json
import os
import subprocess
import sys

here = os.path.dirname(os.path.abspath(__file__))
script = os.path.join(here, "..", "..", "scripts", "bench_to_md.py")
out = sys.argv[1]
os.makedirs(out, exist_ok=True)
for f in os.listdir(out):
    os.remove(os.path.join(out, f))
failures = 0


def check(name, ok):
    global failures
    failures += not ok
    print(f"{'ok  ' if ok else 'FAIL'} {name}")


def bench(name, cpu_ms, **counters):
    return dict(name=name, run_type="iteration", iterations=10, real_time=cpu_ms * 2,
                cpu_time=cpu_ms, time_unit="ms", **counters)


ctx = {"date": "2026-01-01T00:00:00+00:00", "load_avg": [0.5, 0.4, 0.3]}
json.dump({"context": ctx, "benchmarks": [
    bench("BM_Orb_PerFrame/512", 9.5),                       # <= 10 ms: met
    bench("BM_Orb_PerFrame_Homography/512", 10.5),           # <= 10 ms: missed
    bench("BM_PhaseCorrelation_PerFrame/512/iterations:7", 2.0),  # suffix stripped: met
    bench("BM_Peer_PhaseCorrelation/512/1", 12.0, ours_cpu_ms=2.0, peer_cpu_ms=12.0,
          ratio_cpu=6.0, ours_wall_ms=2.5, peer_wall_ms=13.0, ratio_wall=5.2, ours_err=0.004,
          peer_err=0.19, label="phase correlation|cv::phaseCorrelate + Hann|shift RMS px"),
    dict(name="BM_Peer_PhaseCorrelation/512/0", run_type="iteration", error_occurred=True,
         error_message="the peer returned no result", label="phase correlation|no window|px"),
]}, open(os.path.join(out, "bench_registration.json"), "w"))
json.dump({"cores": 2, "load_before": "0.5 0.4 0.3", "load_after": "0.6 0.4 0.3",
           "build_type": "Release", "commit": "abc1234", "cpu_model": "Test CPU"},
          open(os.path.join(out, "machine.json"), "w"))
doc = os.path.join(out, "performance.md")
open(doc, "w").write("# Performance\n\nProse stays.\n\n<!-- generated:summary -->\nold\n"
                     "<!-- /generated:summary -->\n\nMore prose.\n\n<!-- results:bench_gone -->\n"
                     "| BM_Old | 1 | 3 ms |\n<!-- /results:bench_gone -->\n")
subprocess.run([sys.executable, script, out, doc], check=True)
text = open(doc).read()
summary = text.split("<!-- generated:summary -->")[1].split("<!-- /generated:summary -->")[0]
peers = text.split("<!-- generated:peers -->")[1].split("<!-- /generated:peers -->")[0]


def row(block, needle):
    return next((l for l in block.splitlines() if needle in l), "")


check("prose kept", "Prose stays." in text and "More prose." in text and "\nold\n" not in text)
check("ORB similarity 9.5 ms met", "| met |" in row(summary, "`BM_Orb_PerFrame/512`"))
check("ORB homography 10.5 ms missed",
      "**missed**" in row(summary, "`BM_Orb_PerFrame_Homography/512`"))
check("suffix stripped, 2 ms met", "| 2 ms | met |" in row(summary, "`BM_PhaseCorrelation_PerFrame/512`"))
check("ratio 6 met", "| 6 x | met |" in row(summary, "BM_Peer_PhaseCorrelation/512/1"))
check("errored peer row: target missed, not measured",
      "not measured" in row(summary, "BM_Peer_PhaseCorrelation/512/0")
      and "**missed**" in row(summary, "BM_Peer_PhaseCorrelation/512/0"))
check("absent program: missed, not run", "not run" in row(summary, "bench_sim"))
p = row(peers, "BM_Peer_PhaseCorrelation/512/1")
check("peer row: times, ratio, accuracies",
      all(f"| {x} |" in p for x in ("2", "12", "6", "0.004", "0.19", "shift RMS px")))
check("errored peer row shown as not measured",
      "not measured: the peer returned no result" in row(peers, "512/0"))
check("machine facts", "Test CPU" in text and "Release" in text and "abc1234" in text)
check("quiet machine said so", "stayed at or below the core count" in text)
check("a block without JSON keeps no old figure",
      "BM_Old" not in text and "`bench_gone` wrote no results" in text)
check("raw block appended", "<!-- results:bench_registration -->" in text)
sys.exit(1 if failures else 0)
