#!/usr/bin/env python3
"""The demo's scores can fail (scripts/demo_tasks.py): an error over its limit, or one that was
not measured, fails its step and the demo; a skipped step fails the demo; has_task() reads the
control server's real wording for a missing and a present task, and any other answer is an
error, not "present".

usage: test_demo_scoring.py --build BUILD_DIR --out DIR
Prints "N passed, N failed"; exits 1 on any failure.
"""
import argparse
import json
import math
import os
import shutil
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "scripts"))
import demo_tasks  # noqa: E402

results = []


def check(name, ok, detail=""):
    results.append(ok)
    print(f"{'ok  ' if ok else 'FAIL'} {name}" + (f" - {detail}" if detail else ""), flush=True)


def succeeded():
    return {"state": "TASK_STATE_SUCCEEDED", "frames_used": 3, "wall_s": 1.0, "run_dir": ""}


def scoring(out):
    s = demo_tasks.score
    check("an error over its limit fails (Fourier servo 0.108 px, limit 0.1 px)",
          s("servo_fourier", "e", 0.108, "px")["pass"] is False)
    check("an error within its limit passes", s("servo_fourier", "e", 0.05, "px")["pass"] is True)
    check("an error not measured fails", s("servo_fourier", "e", None, "px")["pass"] is False)
    check("a NaN error fails", s("servo_fourier", "e", math.nan, "px")["pass"] is False)
    e = s("depth", "e", 120.0, "um", per=403.0)
    per_dof = demo_tasks.LIMITS["depth"][0]  # half a depth of focus
    check("a limit per depth of focus is converted to um", e["limit"] == per_dof * 403.0 and e["pass"] is True,
          json.dumps(e))
    check("a limit per depth of focus with no depth of focus fails", s("depth", "e", 1.0, "um")["pass"] is False)

    d = demo_tasks.Demo("/nonexistent", "", out)
    ok = d.record("servo (fourier)", "position-fourier", succeeded(),
                  [s("servo_fourier", "|true stage - taught|", 0.108, "px")])
    check("a succeeded task with an error over its limit is a failed step",
          ok is False and d.steps[-1]["status"] == "failed" and "limit" in d.steps[-1]["reason"], d.steps[-1]["reason"])
    d.record("autofocus", "autofocus", succeeded(), [s("autofocus", "|step - best|", 1.0, "focus steps")])
    check("a succeeded task within its limits is a passed step", d.steps[-1]["status"] == "ok")
    d.record("unscored", "x", succeeded(), [])
    check("a step with nothing scored fails", d.steps[-1]["status"] == "failed", d.steps[-1]["reason"])
    d.record("teach", "teach", succeeded(), [], scored=False)
    check("a step declared unscored passes on its task's success", d.steps[-1]["status"] == "ok")
    d.record("failed task", "x", {"state": "TASK_STATE_FAILED", "status": {"reason": "why"}},
             [s("autofocus", "e", 0.0, "focus steps")])
    check("a failed task fails its step even with errors in limit", d.steps[-1]["status"] == "failed")
    check("the demo fails when a step fails", d.write() is False)
    summary = json.load(open(os.path.join(out, "summary.json")))
    errs = [e for st in summary["steps"] for e in st["errors"]]
    check("summary.json gives every error a limit and a pass flag",
          errs and all("limit" in e and isinstance(e["pass"], bool) for e in errs))
    check("summary.json says the demo did not pass", summary["passed"] is False and summary["failed"] == 3)

    d = demo_tasks.Demo("/nonexistent", "", out)
    d.record("autofocus", "autofocus", succeeded(), [s("autofocus", "e", 1.0, "focus steps")])
    check("the demo passes when every step passes", d.write() is True)
    d.skip("depth", "depth", "task not available in this build")
    check("a skipped step fails the demo", d.write() is False)


def has_task(build, out):
    daemons = demo_tasks.Daemons(build, out, "probe", 'specimen = "gold_on_carbon"\ndrift = "none"\n',
                                 {"width": 128, "height": 128, "dwell_ns": 500})
    try:
        d = demo_tasks.Demo(os.path.join(build, "tools", "semservo", "semservo"), daemons.server, out)
        daemons.wait_frames(d)
        check("has_task: a registered task is present", d.has_task("autofocus") is True)
        check("has_task: an unknown task is absent (server: \"no task 'NAME' (available: ...)\")",
              d.has_task("no-such-task") is False)
        # With a key the server does not know, the answer is an error, never "present".
        wrong = os.path.join(out, "wrong.key")
        with open(wrong, "w") as f:
            f.write('[[key]]\nid = "ops"\nrole = "operator"\nsecret = "' + "ab" * 32 + '"\n')
        os.chmod(wrong, 0o600)
        good, os.environ["SEMSERVO_KEY_FILE"] = os.environ["SEMSERVO_KEY_FILE"], wrong
        try:
            d.has_task("autofocus")
            check("has_task: an unauthenticated probe is an error", False, "returned instead of raising")
        except RuntimeError as e:
            check("has_task: an unauthenticated probe is an error", True, str(e)[:120])
        finally:
            os.environ["SEMSERVO_KEY_FILE"] = good
    finally:
        daemons.stop()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--build", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    shutil.rmtree(a.out, ignore_errors=True)
    os.makedirs(a.out)
    scoring(a.out)
    try:
        has_task(a.build, a.out)
    except Exception as e:  # a rig that does not start is a failure, not a skip
        check("daemon pair for the has_task checks", False, str(e))
    failed = results.count(False)
    print(f"{len(results) - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
