#!/usr/bin/env python3
"""scripts/check-layering passes on the tree as it is and fails, naming file:line and the rule,
on each kind of forbidden include planted in a copy of the tree's sources.

usage: test_check_layering.py --source SOURCE_DIR --out DIR
Prints "N passed, N failed"; exits 1 on any failure.
"""
import argparse
import os
import shutil
import subprocess
import sys

SOURCE_EXT = (".cpp", ".hpp", ".h", ".cc", ".c")
TOP = ("common", "proto", "client_lib", "control_server", "image_server", "tools", "tests")

# (file to plant in, the include, words the failure must name)
PLANTS = [
    ("common/src/vision/snr.cpp", '#include "semservo/net/session.hpp"',
     "algorithms (vision, control, scan) must not include net"),
    ("common/src/control/servo.cpp", "#include <boost/asio/io_context.hpp>",
     "algorithms (vision, control, scan) must not include asio"),
    ("common/src/vision/warp.cpp", '#include "semservo/v1/frame.pb.h"',
     "algorithms (vision, control, scan) must not include proto"),
    ("common/src/scan/scan_plan.cpp", '#include "semservo/hw/streaming_daq.hpp"',
     "algorithms (vision, control, scan) must not include hw"),
    ("common/src/net/session.cpp", '#include "semservo/tasks/runner.hpp"',
     "common libraries must not include daemon headers"),
    ("control_server/src/control_server.cpp", '#include "cli.hpp"',
     "libraries and daemons must not include tools/"),
    ("control_server/tasks/task.cpp", '#include "semservo/sim/world.hpp"',
     "sim is reached only from image_server backends, tools/ and tests/"),
    ("control_server/tasks/task.cpp", "#include <visp3/vs/vpServo.h>",
     "ViSP is included only by tools/experiments/"),
]

results = []


def check(name, ok, detail=""):
    results.append(ok)
    print(f"{'ok  ' if ok else 'FAIL'} {name}" + (f" - {detail}" if detail else ""), flush=True)


def copy_sources(src, dst):
    """The tree's C/C++ sources only (no build output, no data)."""
    if os.path.exists(dst):
        shutil.rmtree(dst)
    for top in TOP:
        for d, dirs, files in os.walk(os.path.join(src, top)):
            dirs[:] = [x for x in dirs if not x.startswith(("build", ".")) and x != "node_modules"]
            for f in files:
                if f.endswith(SOURCE_EXT):
                    rel = os.path.relpath(os.path.join(d, f), src)
                    os.makedirs(os.path.join(dst, os.path.dirname(rel)), exist_ok=True)
                    shutil.copyfile(os.path.join(src, rel), os.path.join(dst, rel))


def plant(root, rel, line):
    """Inserts `line` after the file's first #include; returns its 1-based line number."""
    path = os.path.join(root, rel)
    with open(path) as f:
        lines = f.readlines()
    at = next(i for i, l in enumerate(lines) if l.startswith("#include")) + 1
    lines.insert(at, line + "\n")
    with open(path, "w") as f:
        f.writelines(lines)
    return at + 1


def run(script, root):
    p = subprocess.run([sys.executable, script, "--root", root], capture_output=True, text=True)
    return p.returncode, p.stdout + p.stderr


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--source", required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    script = os.path.join(args.source, "scripts", "check-layering")

    code, out = run(script, args.source)
    check("the tree passes", code == 0, out.strip())

    clean = os.path.join(args.out, "clean")
    copy_sources(args.source, clean)
    code, out = run(script, clean)
    check("a copy of the tree's sources passes", code == 0, out.strip())

    for rel, line, rule in PLANTS:
        root = os.path.join(args.out, "planted")
        copy_sources(args.source, root)
        n = plant(root, rel, line)
        code, out = run(script, root)
        inc = line.split(None, 1)[1].strip('"<>')
        named = f"{rel}:{n}: {rule}" in out and inc in out
        check(f"planted {line} in {rel} fails", code == 1 and named, out.strip())
        others = [l for l in out.splitlines() if ": " in l and not l.startswith(f"{rel}:{n}:")
                  and not l.startswith("check-layering:")]
        check(f"only the planted include in {rel} is named", not others, "; ".join(others))

    passed = sum(results)
    print(f"{passed} passed, {len(results) - passed} failed")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
