#!/usr/bin/env python3
"""The task part of the end-to-end demo: drives the control server through the semservo CLI as a
user would, and scores every step against the simulated SEM's ground truth (queried with
`semservo sim truth`, never taken from the tasks' own estimates).

usage: demo_tasks.py --cli PATH --server HOST:PORT --out DIR [--stage]
Writes DIR/summary.json and DIR/report.html; exits 1 if any step failed.
"""
import argparse
import html
import json
import math
import os
import subprocess
import sys
import time


class Demo:
    def __init__(self, cli, server, out):
        self.cli, self.server, self.out = cli, server, out
        self.steps = []
        self.known_tasks = None
        self.taught = None  # truth as teach returned: the position the servo steps return to

    # --- talking to the control server through the CLI -------------------------------------
    def cli_run(self, *args, timeout=300):
        cmd = [self.cli, "--server", self.server, *args]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        return p.returncode, p.stdout, p.stderr

    def truth(self):
        rc, out, err = self.cli_run("--json", "sim", "truth")
        if rc != 0:
            raise RuntimeError(f"sim truth failed: {err.strip() or out.strip()}")
        return json.loads(out)

    def get(self, name):
        rc, out, err = self.cli_run("--json", "get", name)
        if rc != 0:
            raise RuntimeError(f"get {name} failed: {err.strip()}")
        v = json.loads(out).get("value", 0)
        if isinstance(v, dict):  # protobuf Value form
            v = v.get("number", v.get("integer", 0))
        return float(v)

    def set(self, name, value):
        rc, out, err = self.cli_run("set", name, str(value))
        if rc != 0:
            raise RuntimeError(f"set {name} {value} failed: {err.strip()}")

    def run_task(self, task, timeout_s=240, **params):
        args = ["run", task, "--wait", "--json", "--timeout", str(timeout_s)]
        for k, v in params.items():
            args += ["-p", f"{k}={v}"]
        t0 = time.monotonic()
        rc, out, err = self.cli_run(*args, timeout=timeout_s + 30)
        wall = time.monotonic() - t0
        result, started = None, None
        for line in out.splitlines():
            line = line.strip()
            if not line.startswith("{"):
                continue
            ev = json.loads(line)
            if ev.get("event") == "result":
                result = ev.get("result", {})
            elif ev.get("event") == "started":
                started = ev
            elif ev.get("ok") is False and "error" in ev:
                result = {"state": "TASK_STATE_FAILED", "status": {"reason": ev["error"]}}
        if result is None:
            result = {"state": "TASK_STATE_FAILED",
                      "status": {"reason": (err.strip() or out.strip() or f"exit code {rc}")[-300:]}}
        result["_wall_s"] = wall
        result["_started"] = started
        return result

    def has_task(self, task):
        rc, out, err = self.cli_run("run", task, "--json", "-p", "__probe__=1")
        text = (out + err).lower()
        return not ("unknown task" in text or "no such task" in text or "not registered" in text)

    # --- steps -------------------------------------------------------------------------------
    def record(self, name, task, result, errors, note=""):
        state = result.get("state", "") if result else "SKIPPED"
        ok = state in ("TASK_STATE_SUCCEEDED", "SUCCEEDED")
        status = "skipped" if state == "SKIPPED" else ("ok" if ok else "failed")
        reason = ""
        if result and not ok:
            reason = result.get("status", {}).get("reason", "")
        entry = {
            "step": name,
            "task": task,
            "status": status,
            "frames": int(result.get("frames_used", 0)) if result else 0,
            "seconds": round(float(result.get("wall_s", result.get("_wall_s", 0))), 2) if result else 0,
            "errors": errors,
            "run_dir": result.get("run_dir", "") if result else "",
            "reason": reason or note,
        }
        self.steps.append(entry)
        err_txt = ", ".join(f"{e['name']} {e['value']:.4g} {e['unit']}" for e in errors) or "-"
        print(f"  {name}: {status} ({entry['frames']} frames, {entry['seconds']} s); error vs truth: {err_txt}"
              + (f"; {entry['reason']}" if entry["reason"] else ""), flush=True)
        return ok

    def skip(self, name, task, why):
        self.steps.append({"step": name, "task": task, "status": "skipped", "frames": 0, "seconds": 0,
                           "errors": [], "run_dir": "", "reason": why})
        print(f"  {name}: skipped ({why})", flush=True)

    def metric(self, result, *names, default=None):
        m = result.get("metrics", {})
        for n in names:
            if n in m:
                return float(m[n])
        return default

    # --- report ------------------------------------------------------------------------------
    def write(self):
        summary = {"steps": self.steps,
                   "failed": sum(s["status"] == "failed" for s in self.steps),
                   "skipped": sum(s["status"] == "skipped" for s in self.steps)}
        with open(os.path.join(self.out, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        rows = []
        for s in self.steps:
            errs = "<br>".join(f"{html.escape(e['name'])}: {e['value']:.4g} {html.escape(e['unit'])}"
                               for e in s["errors"]) or "&ndash;"
            link = (f"<a href='file://{html.escape(s['run_dir'])}'>{html.escape(os.path.basename(s['run_dir']))}</a>"
                    if s["run_dir"] else "")
            plots = ""
            pd = os.path.join(s["run_dir"], "plots") if s["run_dir"] else ""
            if pd and os.path.isdir(pd):
                plots = "".join(f"<img src='file://{html.escape(os.path.join(pd, p))}' width='320'>"
                                for p in sorted(os.listdir(pd)) if p.endswith(".png"))
            rows.append(f"<tr class='{s['status']}'><td>{html.escape(s['step'])}</td><td>{html.escape(s['task'])}</td>"
                        f"<td>{s['status']}</td><td>{s['frames']}</td><td>{s['seconds']}</td><td>{errs}</td>"
                        f"<td>{html.escape(s['reason'])}</td><td>{link}</td></tr>"
                        + (f"<tr><td colspan='8'>{plots}</td></tr>" if plots else ""))
        page = ("<!doctype html><meta charset='utf-8'><title>semservo demo report</title>"
                "<style>body{font-family:sans-serif}td,th{border:1px solid #ccc;padding:4px}"
                "tr.failed{background:#fdd}tr.skipped{color:#888}table{border-collapse:collapse}</style>"
                "<h1>semservo end-to-end demo on the simulated SEM</h1>"
                "<p>Errors are computed from the simulator's ground truth.</p><table>"
                "<tr><th>step</th><th>task</th><th>status</th><th>frames</th><th>s</th>"
                "<th>error vs truth</th><th>reason</th><th>run</th></tr>" + "".join(rows) + "</table>")
        with open(os.path.join(self.out, "report.html"), "w") as f:
            f.write(page)
        print("\n  step                    status    frames  seconds  error vs truth")
        for s in self.steps:
            errs = "; ".join(f"{e['name']} {e['value']:.4g} {e['unit']}" for e in s["errors"]) or "-"
            print(f"  {s['step']:<23} {s['status']:<9} {s['frames']:>6}  {s['seconds']:>7}  {errs}")
        print(f"\n  summary: {os.path.join(self.out, 'summary.json')}")
        print(f"  report:  {os.path.join(self.out, 'report.html')}")
        return summary["failed"] == 0


def step_quality(d):
    if not d.has_task("quality-monitor"):
        return d.skip("image quality", "quality-monitor", "task not available in this build")
    # The SNR estimator needs a sampled probe (sigma >= 0.8 px): at 256 px the 42 nm probe of
    # the 10,000x field is one pixel and the estimate reads about 5 dB low (docs/results/quality.md,
    # "Limit"), so image quality is checked at 512 px, then the phase's 256 px scan is restored.
    saved = {k: d.get(k) for k in ("width", "height", "dwell_ns")}
    for k, v in (("width", 512), ("height", 512), ("dwell_ns", 1000)):
        d.set(k, v)
    time.sleep(1.0)  # let the frame scanned with the old settings go by
    try:
        r = d.run_task("quality-monitor", frames=10)
        t = d.truth()
    finally:
        for k, v in saved.items():
            d.set(k, int(v))
        time.sleep(1.0)
    errors = []
    snr = d.metric(r, "snr_db_mean", "snr_db")
    if snr is not None and "snr_db" in t:
        errors.append({"name": "SNR (mean over run) - true SNR of last frame", "value": abs(snr - float(t["snr_db"])),
                       "unit": "dB"})
    d.record("image quality", "quality-monitor", r, errors)


def step_autofocus(d):
    if not d.has_task("autofocus"):
        return d.skip("autofocus", "autofocus", "task not available in this build")
    best = float(d.truth()["best_focus_step"])
    start = int(round(best - 120))
    d.set("focus_step", start)
    r = d.run_task("autofocus", method="bracket")
    final = d.get("focus_step")
    best_after = float(d.truth()["best_focus_step"])
    d.record("autofocus", "autofocus", r,
             [{"name": f"|final step - true best| (start {start})", "value": abs(final - best_after),
               "unit": "focus steps"}])


def step_drift(d):
    if not d.has_task("drift-compensation"):
        return d.skip("drift compensation", "drift-compensation", "task not available in this build")
    t0 = d.truth()
    r = d.run_task("drift-compensation", frames=20)
    t1 = d.truth()
    errors = []
    dx, dy = d.metric(r, "dx_px"), d.metric(r, "dy_px")
    span = d.metric(r, "duration_s")
    dt = float(t1["time_s"]) - float(t0["time_s"])
    if None not in (dx, dy, span) and dt > 0:
        # The simulated clock runs on between the truth queries and the task's frames, so the true
        # drift over the task's own span (reference frame -> last estimate) is taken from the true
        # drift velocity across the two queries (the preset is close to linear over a few minutes).
        tdx = (float(t1["drift_px"][0]) - float(t0["drift_px"][0])) / dt * span
        tdy = (float(t1["drift_px"][1]) - float(t0["drift_px"][1])) / dt * span
        print(f"    drift after {span:.1f} s: estimate ({dx:.3f}, {dy:.3f}) px, truth ({tdx:.3f}, {tdy:.3f}) px", flush=True)
        errors.append({"name": "final drift estimate vs true drift over the run", "value": math.hypot(dx - tdx, dy - tdy),
                       "unit": "px"})
    d.record("drift compensation", "drift-compensation", r, errors)



class Daemons:
    """One image server on the simulator and one control server, with keys, on free ports."""

    def __init__(self, build, out, name, sim_toml, sets, fake_devices=False):
        self.build, self.dir = build, os.path.join(out, name)
        os.makedirs(self.dir, exist_ok=True)
        self.procs = []
        keys = []
        for key_id, role in (("ops", "operator"), ("link", "operator")):
            text = f'[[key]]\nid = "{key_id}"\nrole = "{role}"\nsecret = "{os.urandom(32).hex()}"\n'
            path = os.path.join(self.dir, f"{key_id}.key")
            with open(path, "w") as f:
                f.write(text)
            os.chmod(path, 0o600)
            keys.append(text)
        creds = os.path.join(self.dir, "credentials.toml")
        with open(creds, "w") as f:
            f.write("\n".join(keys))
        os.chmod(creds, 0o600)
        self.key = os.path.join(self.dir, "ops.key")
        auth = f'[auth]\ncredentials = "{creds}"\nkey_file = "{os.path.join(self.dir, "link.key")}"\n'
        with open(os.path.join(self.dir, "image.toml"), "w") as f:
            f.write(auth + "[sim]\n" + sim_toml + "\n")
        args = [os.path.join(build, "image_server", "semservo-image-server"), "--config",
                os.path.join(self.dir, "image.toml"), "--backend", "sim", "--virtual-time",
                "--listen", "127.0.0.1:0", "--port-file", os.path.join(self.dir, "image.port")]
        for k, v in sets.items():
            args += ["--set", f"{k}={v}"]
        fake_dir = os.path.join(self.dir, "fake-devices")
        if os.path.exists(os.path.join(fake_dir, "devices.json")):
            os.remove(os.path.join(fake_dir, "devices.json"))
        if fake_devices:
            args += ["--fake-devices", fake_dir]
        self.image_port = self.spawn("image-server", args, os.path.join(self.dir, "image.port"))
        devices = ""
        if fake_devices:
            for _ in range(100):
                if os.path.exists(os.path.join(fake_dir, "devices.json")):
                    break
                time.sleep(0.1)
            dev = json.load(open(os.path.join(fake_dir, "devices.json")))
            nv40 = dev.get("nv40") or dev.get("nv40_path") or dev.get("stage")
            if isinstance(nv40, dict):
                nv40 = nv40.get("path")
            devices = f'[devices]\nstage = "nv40"\nstage_port = "{nv40}"\ngripper = "fake"\n'
            print(f"  fake NV 40/3 amplifier on {nv40}, acting on the simulated stage", flush=True)
            mm3a = dev.get("mm3a")
            if isinstance(mm3a, dict):
                mm3a = mm3a.get("path")
            if mm3a:
                devices += f'manipulator = "mm3a"\nmanipulator_port = "{mm3a}"\n'
                print(f"  fake MM3A manipulator controller on {mm3a}", flush=True)
        with open(os.path.join(self.dir, "control.toml"), "w") as f:
            f.write(auth + f'[runs]\ndir = "{os.path.join(out, "runs")}"\n' + devices)
        if os.path.exists(os.path.join(self.dir, "dashboard.port")):  # left by an earlier demo
            os.remove(os.path.join(self.dir, "dashboard.port"))
        self.control_port = self.spawn(
            "control-server",
            [os.path.join(build, "control_server", "semservo-control-server"), "--config",
             os.path.join(self.dir, "control.toml"), "--listen", "127.0.0.1:0", "--image-server",
             f"127.0.0.1:{self.image_port}", "--port-file", os.path.join(self.dir, "control.port"),
             "--dashboard", "127.0.0.1:0", "--dashboard-port-file", os.path.join(self.dir, "dashboard.port")],
            os.path.join(self.dir, "control.port"))
        os.environ["SEMSERVO_KEY_FILE"] = self.key
        self.server = f"127.0.0.1:{self.control_port}"
        print(f"  image server 127.0.0.1:{self.image_port}, control server {self.server} ({sim_toml.strip().replace(chr(10), ', ')})",
              flush=True)
        self.print_dashboard()

    def print_dashboard(self):
        port_file = os.path.join(self.dir, "dashboard.port")
        for _ in range(50):
            if os.path.exists(port_file) and open(port_file).read().strip():
                port = int(open(port_file).read().strip())
                print(f"  dashboard while this step runs: http://127.0.0.1:{port}/ (log in with key 'ops' from {self.key})",
                      flush=True)
                return
            time.sleep(0.1)
        print("  dashboard: not running (see control-server.log)", flush=True)

    def spawn(self, name, args, port_file):
        if os.path.exists(port_file):  # left by an earlier demo in the same folder
            os.remove(port_file)
        log = open(os.path.join(self.dir, f"{name}.log"), "w")
        p = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(p)
        for _ in range(200):
            if os.path.exists(port_file) and open(port_file).read().strip():
                return int(open(port_file).read().strip())
            if p.poll() is not None:
                raise RuntimeError(f"{name} exited with {p.returncode}: see {log.name}")
            time.sleep(0.05)
        raise RuntimeError(f"{name} did not report its port within 10 s")

    def wait_frames(self, d):
        for _ in range(100):
            rc, out, _ = d.cli_run("--json", "status")
            if rc == 0 and '"image_server_connected":true' in out.replace(" ", ""):
                return
            time.sleep(0.1)
        raise RuntimeError("control server never connected to the image server")

    def stop(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def step_depth(d):
    if not d.has_task("depth"):
        return d.skip("gripper-to-part depth", "depth", "task not available in this build")
    r = d.run_task("depth")
    t = d.truth()
    errors = []
    z = d.metric(r, "z_io_um")
    gz = t.get("gripper_um")
    if z is not None and isinstance(gz, list) and len(gz) >= 3:
        # The gripper hangs gripper_um[2] above the parts' substrate in the simulated world.
        errors.append({"name": "Z_io - true gripper height above the parts", "value": abs(z - float(gz[2])),
                       "unit": "um"})
    d.record("gripper-to-part depth", "depth", r, errors,
             "" if errors else "no truth height for the gripper in the simulator's truth query")


def step_shape(d):
    if not d.has_task("shape-from-focus"):
        return d.skip("shape from focus", "shape-from-focus", "task not available in this build")
    r = d.run_task("shape-from-focus", range_um=150.0)
    d.record("shape from focus", "shape-from-focus", r, [],
             "height map RMS against truth is measured in tests/integration/tasks_focus.cpp (the truth map is not served over the wire)")


def wait_sim_s(d, s):
    """Waits until the simulator's clock (virtual: it runs as frames are scanned) has run s seconds;
    returns the truth at that moment."""
    t0 = float(d.truth()["time_s"])
    deadline = time.monotonic() + 60
    while True:
        t = d.truth()
        if float(t["time_s"]) >= t0 + s or time.monotonic() > deadline:
            return t
        time.sleep(0.05)


def stage_px(t, ref):
    return math.hypot(float(t["stage_um"][0]) - float(ref["stage_um"][0]),
                      float(t["stage_um"][1]) - float(ref["stage_um"][1])) * 1000 / float(t["pixel_size_nm"])


def step_servo(d, method):
    task = f"position-{method}"
    if not d.has_task(task):
        return d.skip(f"servo ({method})", task, "task not available in this build")
    if d.taught is None:
        return d.skip(f"servo ({method})", task, "no taught position (teach failed)")
    rc, _, err = d.cli_run("stage", "move", "52", "34", "--unit", "V")
    if rc != 0:
        raise RuntimeError(f"stage move failed: {err.strip()}")
    t_start = d.truth()
    r = d.run_task(task)
    t_end = d.truth()
    # Nothing corrects the creep once the task has returned: scored again 1 s of simulated time later.
    t_later = wait_sim_s(d, 1.0)
    errors = [{"name": f"|true stage - taught position| at return (start {stage_px(t_start, d.taught):.2f} px away)",
               "value": stage_px(t_end, d.taught), "unit": "px"},
              {"name": "same, 1 s (simulated) after return", "value": stage_px(t_later, d.taught), "unit": "px"}]
    residual = d.metric(r, "residual_px")
    if residual is not None:
        errors.append({"name": "residual the task measured by image 1 s after converging", "value": residual,
                       "unit": "px"})
    d.record(f"servo ({method})", task, r, errors)


def step_teach(d):
    for args in (("stage", "move", "40", "40", "--unit", "V"),):
        rc, _, err = d.cli_run(*args)
        if rc != 0:
            raise RuntimeError(f"{' '.join(args)} failed: {err.strip()}")
    r = d.run_task("calibrate-stage", step_um=4)
    errors = []
    rot = d.metric(r, "rotation_deg")
    t = d.truth()
    if rot is not None and "stage_rotation_deg" in t:
        # Compared as magnitudes: calibrate-stage reads about -1.9 deg for the simulator's +2 deg
        # stage rotation (the two state the angle with opposite signs).
        errors.append({"name": "|stage-to-scan rotation| - |true stage rotation|",
                       "value": abs(abs(rot) - abs(float(t["stage_rotation_deg"]))), "unit": "deg"})
    d.record("calibrate stage (cVp)", "calibrate-stage", r, errors)
    # The operator records I* once the platform has crept to rest after the moves; the taught
    # position is the true stage position read as teach returns, a simulated second or two after
    # I* was scanned (the clock runs on during the CLI calls): a minute after the 40 um approach
    # the platform creeps about 0.005 px/s, 0.02 px/s after 15 s.
    wait_sim_s(d, 60.0)
    r = d.run_task("teach")
    if d.record("teach desired image", "teach", r, []):
        d.taught = d.truth()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--build", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    cli = os.path.join(a.build, "tools", "semservo", "semservo")
    d = Demo(cli, "", a.out)
    phases = [
        ("gold", 'specimen = "gold_on_carbon"\ndrift = "strong"\n', {"width": 256, "height": 256, "dwell_ns": 4000},
         False, (step_quality, step_autofocus, step_drift)),
        ("gripper", 'specimen = "gripper_over_parts"\ndrift = "none"\n',
         {"width": 256, "height": 256, "dwell_ns": 10000}, False, (step_depth, step_shape)),
        ("servo", 'specimen = "microparts"\ndrift = "none"\nmagnification = 300\n', {"width": 512, "height": 512, "dwell_ns": 1440},
         True, (step_teach, lambda d: step_servo(d, "fourier"), lambda d: step_servo(d, "photometric"))),
    ]
    for name, sim_toml, sets, fakes, steps in phases:
        print(f"\n== phase '{name}'", flush=True)
        daemons = None
        try:
            daemons = Daemons(a.build, a.out, name, sim_toml, sets, fakes)
            d.server = daemons.server
            daemons.wait_frames(d)
            for step in steps:
                try:
                    step(d)
                except Exception as e:  # a step that cannot run is a failed step, not a crash
                    d.steps.append({"step": name, "task": "", "status": "failed", "frames": 0, "seconds": 0,
                                    "errors": [], "run_dir": "", "reason": str(e)})
                    print(f"  failed: {e}", flush=True)
        except Exception as e:
            d.steps.append({"step": f"phase {name}", "task": "", "status": "failed", "frames": 0, "seconds": 0,
                            "errors": [], "run_dir": "", "reason": str(e)})
            print(f"  phase {name} failed: {e}", flush=True)
        finally:
            if daemons:
                daemons.stop()
    sys.exit(0 if d.write() else 1)


if __name__ == "__main__":
    main()
