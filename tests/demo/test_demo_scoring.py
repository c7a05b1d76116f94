#!/usr/bin/env python3
"""The demo's scores can fail (scripts/demo_tasks.py): an error over its limit, or one that was
not measured, fails its step and the demo (pick-and-place: off target in position or rotation,
a force over its limit, a part left stuck or another disturbed, no handling truth); a skipped step fails the demo; has_task() reads the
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


def handling_truth(parts, max_force=5.0, events=(), finger_angle=None, time_s=None):
    h = {"parts": [{"id": i, "x_um": x, "y_um": y, "z_um": 0.0, "rotation_deg": r, "state": st}
                   for i, (x, y, r, st) in enumerate(parts)],
         "max_finger_force_un": max_force, "collision": any(e["kind"] == "collision" for e in events),
         "events": list(events)}
    if finger_angle is not None:
        h["finger_angle_deg"] = finger_angle
    return {"handling": h, "time_s": 100.0 if time_s is None else time_s}


def pick_and_place_scoring(out):
    sp = demo_tasks.score_pick_and_place
    rest = ("on_substrate",)
    before = handling_truth([(10.0, 5.0, 3.0) + rest, (40.0, -8.0, -2.0) + rest])

    def after(x, y, r, state="on_substrate", **kw):
        return handling_truth([(x, y, r, state), (40.0, -8.0, -2.0, "on_substrate")], **kw)

    errs, notes = sp(before, after(30.3, 5.2, 0.4, time_s=280.0), 20.0, 0.0, 0.0)
    check("pick-and-place: the part 0.36 um and 0.4 deg from the target passes",
          all(e["pass"] for e in errs) and abs(errs[0]["value"] - math.hypot(0.3, 0.2)) < 1e-9 and
          errs[4]["value"] == 180.0, notes[0])
    errs, _ = sp(before, after(30.0, 5.0, 0.0, time_s=730.0), 20.0, 0.0, 0.0)
    check("pick-and-place: 630 s of simulated time fails (limit 10 minutes)",
          errs[4]["pass"] is False and all(e["pass"] for e in errs[:4]), demo_tasks.fmt_error(errs[4]))
    errs, _ = sp(before, after(30.6, 5.0, 0.0), 20.0, 0.0, 0.0)
    check("pick-and-place: 0.6 um from the target fails (limit 0.5 um)",
          errs[0]["pass"] is False and errs[0]["limit"] == 0.5, demo_tasks.fmt_error(errs[0]))
    errs, _ = sp(before, after(30.0, 5.0, 1.3), 20.0, 0.0, 0.0)
    check("pick-and-place: 1.3 deg from the target rotation fails (limit 1 deg)",
          errs[0]["pass"] is True and errs[1]["pass"] is False, demo_tasks.fmt_error(errs[1]))
    errs, _ = sp(before, after(30.0, 5.0, 89.5), 20.0, 0.0, 0.0)
    check("pick-and-place: a square part at 89.5 deg is 0.5 deg from 0 deg",
          abs(errs[1]["value"] - 0.5) < 1e-9 and errs[1]["pass"] is True)
    errs, _ = sp(before, after(10.0, 5.0, 3.0), 20.0, 0.0, 0.0)
    check("pick-and-place: a part left where it was fails (20 um from the target)",
          errs[0]["pass"] is False and abs(errs[0]["value"] - 20.0) < 1e-9)
    errs, notes = sp(before, after(30.0, 5.0, 0.0, "stuck"), 20.0, 0.0, 0.0)
    check("pick-and-place: a part still stuck to a finger fails", errs[3]["pass"] is False, "; ".join(notes[1:]))
    errs, _ = sp(before, after(30.0, 5.0, 0.0, max_force=8.4), 20.0, 0.0, 0.0, max_force_un=8.0)
    check("pick-and-place: a finger force over max_force_un fails", errs[2]["pass"] is False and errs[2]["limit"] == 8.0,
          demo_tasks.fmt_error(errs[2]))
    errs, _ = sp(before, after(30.0, 5.0, 0.0, events=[{"kind": "collision", "part": -1, "force_un": 25.0}]),
                 20.0, 0.0, 0.0)
    check("pick-and-place: a finger collision fails", errs[3]["pass"] is False)
    moved_other = handling_truth([(30.0, 5.0, 0.0, "on_substrate"), (41.0, -8.0, -2.0, "on_substrate")])
    errs, notes = sp(before, moved_other, 20.0, 0.0, 0.0)
    check("pick-and-place: another part pushed 1 um fails", errs[3]["pass"] is False, "; ".join(notes[1:]))
    errs, _ = sp(before, after(30.0, 5.0, 2.1, finger_angle=2.0), 20.0, 0.0, None)
    check("pick-and-place: with no target rotation the fingers' angle is the target", errs[1]["pass"] is True and
          abs(errs[1]["value"] - 0.1) < 1e-9)
    turned = after(30.0, 5.0, -2.4)
    turned["stage_rotation_deg"] = 3.0
    errs, _ = sp(before, turned, 20.0, 0.0, None)
    check("pick-and-place: without finger_angle_deg the fingers' angle is minus the stage rotation (chamber y)",
          abs(errs[1]["value"] - 0.6) < 1e-9 and errs[1]["pass"] is True, demo_tasks.fmt_error(errs[1]))
    errs, _ = sp(before, after(30.0, 5.0, 0.0), 20.0, 0.0, None)
    check("pick-and-place: a rotation target the truth does not give is not measured, and fails",
          errs[1]["value"] is None and errs[1]["pass"] is False)
    errs, notes = sp({"time_s": 1.0}, {"time_s": 2.0}, 20.0, 0.0, 0.0)
    check("pick-and-place: a truth without a handling section fails", not any(e["pass"] for e in errs), notes[0])
    d = demo_tasks.Demo("/nonexistent", "", out)
    errs, _ = sp(before, after(30.6, 5.0, 0.0), 20.0, 0.0, 0.0)
    check("pick-and-place: a succeeded run 0.6 um off is a failed step",
          d.record("pick and place", "pick-and-place", succeeded(), errs) is False and
          "0.6 um > limit 0.5 um" in d.steps[-1]["reason"],
          d.steps[-1]["reason"])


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
    pick_and_place_scoring(a.out)
    try:
        has_task(a.build, a.out)
    except Exception as e:  # a rig that does not start is a failure, not a skip
        check("daemon pair for the has_task checks", False, str(e))
    failed = results.count(False)
    print(f"{len(results) - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
