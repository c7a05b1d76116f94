#!/usr/bin/env python3
"""The task part of the end-to-end demo: drives the control server through the semservo CLI as a
user would, and scores every step against the simulated SEM's ground truth (queried with
`semservo sim truth`, never taken from the tasks' own estimates). Each error has a limit (LIMITS
below, with where the promise comes from); a step passes only when its task succeeded and every
error was measured and is within its limit.

usage: demo_tasks.py --build BUILD_DIR --out DIR [--phase NAME ...]
Writes DIR/summary.json and DIR/report.html; exits 1 if any step failed or was skipped.
"""
import argparse
import array
import csv
import html
import json
import math
import os
import struct
import subprocess
import sys
import time

# One row per scored error: the limit in its unit, and why that limit. A limit given per
# "depth of focus" or "WD step" is converted to um with the truth (depth of focus) or the run
# (its WD step) when the step is scored.
LIMITS = {
    "snr": (1.0, "dB", "the SNR estimate is promised within 1 dB of the true SNR (docs/results/quality.md: "
                       "0.08 dB mean error on the simulator; thesis 3.3: under 10 % error above 12 dB)"),
    "snr_fast_scan": (0.5, "dB", "with row offset/gain, 0.3 px scan-line jitter, mains hum and the detector's "
                                 "bandwidth (the simulator's fast_scan_real_detector preset) the SNR estimate is "
                                 "promised within 0.5 dB (MAE 0.39 dB over 8 specimens at this operating point, "
                                 "tests/unit/quality/test_snr_sim.cpp)"),
    "jitter": (0.05, "px", "the scan-line jitter (RMS) within 0.05 px of the truth (MAE 0.020 px over 8 specimens)"),
    "stigmation": (3.0, "% points", "autostigmate ends within 3 % points of the truth's best stigmators from 30-40 "
                                    "points off (10 of 10 seeds within 0.14-0.43, docs/results/focus.md, "
                                    "\"Stigmation\")"),
    "autofocus": (2.0, "focus steps", "thesis tables 4.3-4.6: the autofocus lands 1-5 steps from the search's "
                                      "best, 2 on average on SiO2; ours is within 1 step in 317 of 320 seeded runs "
                                      "(docs/results/focus.md)"),
    "drift_final": (0.1, "px", "drift tracked within 0.1 px of the true drift (tests/integration/tasks_drift.cpp, "
                               "docs/tasks.md: 0.009-0.012 px RMS measured)"),
    "drift_rms": (0.1, "px", "same promise over every estimated frame of the run"),
    "depth": (0.5, "depth of focus", "the inter-object depth is resolved to half a depth of focus (thesis 4.2, eq. 4.2): "
                                     "6-27 um in three demo runs, 6-52 um against 403 um in runs of "
                                     "tests/integration/tasks_focus.cpp at this operating point, 7-55 um over 10 "
                                     "seeds (docs/results/focus.md)"),
    "shape": (1.0, "WD step", "height map RMS within one WD step of the stack (docs/tasks.md; thesis 4.3 resolves "
                              "heights to the stack's spacing)"),
    "rotation": (0.5, "deg", "registration to about 0.05 px (docs/results/drift.md) over the 4 um calibration "
                             "moves (about 6 px at 300x) fixes the stage axes' angle to about 0.5 deg"),
    "servo_fourier": (0.1, "px", "position-fourier reports convergence below threshold_px = 0.1 px "
                                 "(docs/tasks-servo.md); by truth, also 1 s after return"),
    "placement": (0.5, "um", "pick-and-place: the part within 0.5 um of the target in >= 9 of 10 seeds (issue L); "
                             "by truth, the part's centre in the specimen frame against its start plus "
                             "(target_dx_um, target_dy_um)"),
    "placement_angle": (1.0, "deg", "pick-and-place: the part within 1 deg of the target rotation (issue L), "
                                    "taken modulo 90 deg (the parts are square)"),
    "placement_force": (1.0, "max_force_un", "the largest true finger force of the run never over the task's "
                                             "max_force_un (issue L: grip force never over its limit)"),
    "placement_time": (600.0, "s", "the whole pick-and-place within 10 minutes of simulated time (issue L), by the "
                                   "truth's clock read before and after the run"),
    "placement_left": (0.0, "parts", "at the end no part is held, stuck to a finger or dropped, and no part but "
                                     "the one placed moved by more than the placement limit"),
    "servo_photometric": (0.1, "px", "position-photometric reports convergence below threshold_px = 0.1 px "
                                     "(docs/tasks-servo.md); the truth must agree"),
}


def read_float_tiff(path):
    """(width, height, values) of an uncompressed single-channel 32-bit float TIFF, the layout
    semservo writes (common/src/io/image_file.cpp: height maps in um)."""
    with open(path, "rb") as f:
        data = f.read()
    bo = {b"II": "<", b"MM": ">"}.get(data[:2])
    if bo is None or struct.unpack(bo + "H", data[2:4])[0] != 42:
        raise ValueError(f"{path}: not a TIFF file")
    ifd = struct.unpack(bo + "I", data[4:8])[0]
    n = struct.unpack(bo + "H", data[ifd:ifd + 2])[0]
    tags = {}
    for k in range(n):
        tag, typ, count = struct.unpack(bo + "HHI", data[ifd + 2 + 12 * k: ifd + 10 + 12 * k])
        fmt = {3: "H", 4: "I"}.get(typ)
        if fmt is None:
            continue
        size = struct.calcsize(fmt) * count
        at = ifd + 10 + 12 * k
        if size > 4:
            at = struct.unpack(bo + "I", data[at:at + 4])[0]
        tags[tag] = struct.unpack(bo + fmt * count, data[at:at + size])
    w, h = tags[256][0], tags[257][0]
    if tags.get(258, (1,))[0] != 32 or tags.get(339, (1,))[0] != 3 or tags.get(259, (1,))[0] != 1 \
            or tags.get(277, (1,))[0] != 1:
        raise ValueError(f"{path}: not an uncompressed single-channel 32-bit float TIFF")
    raw = b"".join(data[o:o + c] for o, c in zip(tags[273], tags[279]))
    values = array.array("f")
    values.frombytes(raw[:4 * w * h])
    if (bo == "<") != (sys.byteorder == "little"):
        values.byteswap()
    if len(values) != w * h:
        raise ValueError(f"{path}: {len(values)} values for {w}x{h} pixels")
    return w, h, values


def score(key, name, value, unit, per=None):
    """One error with its limit (LIMITS[key]) in the error's unit and whether it passes. `per` is
    the size of LIMITS' unit in `unit` (e.g. the depth of focus in um) when the two differ. An
    error that could not be measured (None, NaN) does not pass."""
    lim, lim_unit, why = LIMITS[key]
    if lim_unit != unit:
        if per is None or not per > 0:
            return {"name": name, "value": value, "unit": unit, "limit": None, "pass": False,
                    "limit_rule": f"{lim:g} {lim_unit}, not known for this run", "why": why}
        limit, rule = lim * per, f"{lim:g} {lim_unit} ({per:.4g} {unit})"
    else:
        limit, rule = lim, f"{lim:g} {unit}"
    ok = value is not None and math.isfinite(value) and value <= limit
    return {"name": name, "value": value, "unit": unit, "limit": limit, "pass": ok, "limit_rule": rule, "why": why}


def fmt_error(e):
    v = "not measured" if e["value"] is None else f"{e['value']:.4g} {e['unit']}"
    lim = "?" if e["limit"] is None else f"{e['limit']:.4g}"
    return f"{e['name']} {v} (limit {lim}: {'pass' if e['pass'] else 'FAIL'})"


class Demo:
    def __init__(self, cli, server, out):
        self.cli, self.server, self.out = cli, server, out
        self.steps = []
        self.teach_truth = None  # truth as teach returned: the position the servo steps return to

    # --- talking to the control server through the CLI -------------------------------------
    def cli_run(self, *args, timeout=300):
        cmd = [self.cli, "--server", self.server, *args]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        return p.returncode, p.stdout, p.stderr

    def truth(self, height_map=None, drift_at=()):
        args = ["--json", "sim", "truth"]
        if height_map:
            args += ["--height-map", height_map]
        for t in drift_at:
            args += ["--drift-at", repr(float(t))]
        rc, out, err = self.cli_run(*args)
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
        # The runner refuses an unknown task with "no task 'NAME' (available: ...)" and a known one,
        # before starting it, with "task NAME has no parameter '__probe__'". Anything else (no key,
        # server gone) is not an answer.
        rc, out, err = self.cli_run("run", task, "--json", "-p", "__probe__=1")
        text = out + err
        if f"no task '{task}'" in text:
            return False
        if "has no parameter '__probe__'" in text:
            return True
        raise RuntimeError(f"cannot tell whether task '{task}' exists (exit {rc}): {text.strip()[-300:]}")

    # --- steps -------------------------------------------------------------------------------
    def record(self, name, task, result, errors, note="", scored=True):
        """A step passes when its task succeeded and every error is within its limit; a step
        meant to be scored with no error measured fails."""
        state = result.get("state", "") if result else ""
        task_ok = state in ("TASK_STATE_SUCCEEDED", "SUCCEEDED")
        over = [e for e in errors if not e["pass"]]
        reasons = []
        if not task_ok:
            reasons.append(result.get("status", {}).get("reason", "") or f"task ended {state or 'without a result'}")
        reasons += [f"{e['name']}: " + ("not measured" if e["value"] is None else
                                        f"{e['value']:.4g} {e['unit']} > limit {e['limit_rule']}") for e in over]
        if scored and not errors:
            reasons.append("nothing was scored against the truth")
        ok = task_ok and not reasons
        entry = {
            "step": name,
            "task": task,
            "status": "ok" if ok else "failed",
            "task_state": state,
            "frames": int(result.get("frames_used", 0)) if result else 0,
            "seconds": round(float(result.get("wall_s", result.get("_wall_s", 0))), 2) if result else 0,
            "errors": errors,
            "run_dir": result.get("run_dir", "") if result else "",
            "reason": "; ".join(r for r in reasons if r) or note,
        }
        self.steps.append(entry)
        err_txt = "; ".join(fmt_error(e) for e in errors) or "-"
        print(f"  {name}: {entry['status']} ({entry['frames']} frames, {entry['seconds']} s); error vs truth: {err_txt}"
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
                   "skipped": sum(s["status"] == "skipped" for s in self.steps),
                   "limits": {k: {"limit": v[0], "unit": v[1], "why": v[2]} for k, v in LIMITS.items()}}
        summary["passed"] = summary["failed"] == 0 and summary["skipped"] == 0 and bool(self.steps)
        with open(os.path.join(self.out, "summary.json"), "w") as f:
            json.dump(summary, f, indent=2)
        rows = []
        for s in self.steps:
            errs = "<br>".join(html.escape(fmt_error(e)) for e in s["errors"]) or "&ndash;"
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
        limits = "".join(f"<tr><td>{html.escape(k)}</td><td>{v[0]:g} {html.escape(v[1])}</td><td>{html.escape(v[2])}</td></tr>"
                         for k, v in LIMITS.items())
        page = ("<!doctype html><meta charset='utf-8'><title>semservo demo report</title>"
                "<style>body{font-family:sans-serif}td,th{border:1px solid #ccc;padding:4px}"
                "tr.failed{background:#fdd}tr.skipped{background:#fdd;color:#888}table{border-collapse:collapse}</style>"
                "<h1>semservo end-to-end demo on the simulated SEM</h1>"
                f"<p><b>{'all steps passed' if summary['passed'] else 'FAILED: ' + str(summary['failed']) + ' failed, ' + str(summary['skipped']) + ' skipped'}</b>. "
                "Errors are computed from the simulator's ground truth; a step passes when its task succeeded "
                "and every error is within its limit.</p><table>"
                "<tr><th>step</th><th>task</th><th>status</th><th>frames</th><th>s</th>"
                "<th>error vs truth (limit)</th><th>reason</th><th>run</th></tr>" + "".join(rows) + "</table>"
                "<h2>Limits</h2><table><tr><th>error</th><th>limit</th><th>why</th></tr>" + limits + "</table>")
        with open(os.path.join(self.out, "report.html"), "w") as f:
            f.write(page)
        print("\n  step                    status   frames  seconds  error vs truth (limit)")
        for s in self.steps:
            errs = s["errors"] or [None]
            for k, e in enumerate(errs):
                head = (f"  {s['step']:<23} {s['status']:<8} {s['frames']:>6}  {s['seconds']:>7}  " if k == 0
                        else " " * 50)
                if e is None:
                    print(head + "-" + (f"  [{s['reason']}]" if s["status"] != "ok" and s["reason"] else ""))
                    continue
                v = "not measured" if e["value"] is None else f"{e['value']:.4g} {e['unit']}"
                print(head + f"{e['name']}: {v} (limit {e['limit_rule']}) {'pass' if e['pass'] else 'FAIL'}")
            if s["status"] != "ok" and s["errors"] and s["reason"]:
                print(" " * 50 + f"[{s['reason']}]")
        print("\n  limits (scripts/demo_tasks.py LIMITS):")
        for k, v in LIMITS.items():
            print(f"    {k:<18} {v[0]:g} {v[1]:<15} {v[2]}")
        verdict = ("all steps passed" if summary["passed"] else
                   f"FAILED: {summary['failed']} step(s) failed, {summary['skipped']} skipped")
        print(f"\n  {verdict}")
        print(f"  summary: {os.path.join(self.out, 'summary.json')}")
        print(f"  report:  {os.path.join(self.out, 'report.html')}")
        return summary["passed"]


class Daemons:
    """One image server on the simulator and one control server, with keys, on free ports."""

    def __init__(self, build, out, name, sim_toml, sets, fake_devices=False, external_scan=None):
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
        fake_dir = os.path.join(self.dir, "fake-devices")
        # external_scan: the [external_scan] table's keys; semservo's own scan played by the
        # simulated DAQ, the column set through the RemCon32 driver and the fake the server hosts.
        backend = ["--backend", "sim"]
        table = ""
        if external_scan is not None:
            backend = ["--backend", "external-scan", "--daq", "sim", "--column",
                       f"remcon:{os.path.join(fake_dir, 'remcon')}"]
            table = "[external_scan]\n" + "".join(f"{k} = {v}\n" for k, v in external_scan.items())
        with open(os.path.join(self.dir, "image.toml"), "w") as f:
            f.write(auth + table + "[sim]\n" + sim_toml + "\n")
        args = [os.path.join(build, "image_server", "semservo-image-server"), "--config",
                os.path.join(self.dir, "image.toml"), *backend, "--virtual-time",
                "--listen", "127.0.0.1:0", "--port-file", os.path.join(self.dir, "image.port")]
        for k, v in sets.items():
            args += ["--set", f"{k}={v}"]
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
            devices = f'[devices]\nstage = "nv40"\nstage_port = "{nv40}"\n'
            print(f"  fake NV 40/3 amplifier on {nv40}, acting on the simulated stage", flush=True)
            daq = dev.get("daq")
            if daq:  # the FT-G32's DAQ on the World's jaws and force sensor (hw::SerialDaq)
                devices += f'gripper = "serial-daq"\ngripper_port = "{daq}"\n'
                print(f"  FT-G32 gripper's DAQ bridge on {daq}, acting on the simulated gripper", flush=True)
            else:
                devices += 'gripper = "fake"\n'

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
    snr = d.metric(r, "snr_db_mean")
    d.record("image quality", "quality-monitor", r,
             [score("snr", "|SNR (mean over run) - true SNR of last frame|",
                    None if snr is None or "snr_db" not in t else abs(snr - float(t["snr_db"])), "dB")])


def step_quality_fast_scan(d):
    """The SNR and the scan-line jitter on frames with real scan artefacts, at the simulator's
    default operating point (512 px, 360 ns, 10,000x), against the truth. The line-noise share is
    not scored here: the truth's share counts the mains hum, whose stripes change slowly from line
    to line (a 50 Hz period is 32 lines here) and read as specimen to a single-image estimate;
    the monitor's 10-frame mean read 0.29 against the truth's 0.35 (tests/unit/quality/
    test_snr_sim.cpp holds the per-frame share within 0.05 over 8 specimens)."""
    if not d.has_task("quality-monitor"):
        return d.skip("image quality, fast scan", "quality-monitor", "task not available in this build")
    r = d.run_task("quality-monitor", frames=10)
    t = d.truth()
    n = t.get("noise", {})
    snr = d.metric(r, "snr_db_mean")
    jit = d.metric(r, "jitter_px_mean")
    d.record("image quality, fast scan", "quality-monitor", r,
             [score("snr_fast_scan", "|SNR (mean over run) - true SNR of last frame|",
                    None if snr is None or "snr_db" not in t else abs(snr - float(t["snr_db"])), "dB"),
              score("jitter", "|scan-line jitter - truth|",
                    None if jit is None or "jitter_px_rms" not in n else abs(jit - float(n["jitter_px_rms"])),
                    "px")])


def step_autostigmate(d):
    if not d.has_task("autostigmate"):
        return d.skip("autostigmation", "autostigmate", "task not available in this build")
    t0 = d.truth()
    d.set("wd_mm", float(t0["wd_mm"]))  # in focus: the best stigmators there
    t0 = d.truth()
    bx, by = float(t0["best_stigmator_x"]), float(t0["best_stigmator_y"])
    d.set("stigmator_x", round(bx + 35, 2))
    d.set("stigmator_y", round(by - 32, 2))
    r = d.run_task("autostigmate")
    t = d.truth()
    err = max(abs(d.get("stigmator_x") - float(t["best_stigmator_x"])),
              abs(d.get("stigmator_y") - float(t["best_stigmator_y"])))
    d.record("autostigmation", "autostigmate", r,
             [score("stigmation", "max over x, y of |stigmator - true best| (start +35, -32)", err,
                    "% points")])


def step_autofocus(d, label="autofocus"):
    if not d.has_task("autofocus"):
        return d.skip(label, "autofocus", "task not available in this build")
    best = float(d.truth()["best_focus_step"])
    start = int(round(best - 120))
    d.set("focus_step", start)
    r = d.run_task("autofocus", method="bracket")
    final = d.get("focus_step")
    best_after = float(d.truth()["best_focus_step"])
    d.record(label, "autofocus", r,
             [score("autofocus", f"|final step - true best| (start {start})", abs(final - best_after), "focus steps")])


def step_drift(d):
    if not d.has_task("drift-compensation"):
        return d.skip("drift compensation", "drift-compensation", "task not available in this build")
    r = d.run_task("drift-compensation", frames=20)
    dx, dy = d.metric(r, "dx_px"), d.metric(r, "dy_px")
    t_ref, span = d.metric(r, "t_ref_s"), d.metric(r, "duration_s")
    rows = []
    traj = os.path.join(r.get("run_dir", ""), "trajectory.csv")
    if os.path.exists(traj):
        with open(traj) as f:
            rows = [row for row in csv.DictReader(f) if row["estimated"] == "1"]
    final_err = rms = None
    if None not in (dx, dy, t_ref, span) and rows:
        # The true drift when the run's frames were scanned (mid-scan times on the frames' clock,
        # as the task measures them), read from the simulator after the run.
        times = [t_ref, t_ref + span] + [t_ref + float(row["t_s"]) for row in rows]
        at = [a["drift_px"] for a in d.truth(drift_at=times)["drift_at"]]
        true = [(a[0] - at[0][0], a[1] - at[0][1]) for a in at]
        final_err = math.hypot(dx - true[1][0], dy - true[1][1])
        rms = math.sqrt(sum((float(row["dx_px"]) - tx) ** 2 + (float(row["dy_px"]) - ty) ** 2
                            for row, (tx, ty) in zip(rows, true[2:])) / len(rows))
        print(f"    drift after {span:.1f} s: estimate ({dx:.3f}, {dy:.3f}) px, truth ({true[1][0]:.3f}, {true[1][1]:.3f}) px",
              flush=True)
    d.record("drift compensation", "drift-compensation", r,
             [score("drift_final", "final drift estimate - true drift over the run", final_err, "px"),
              score("drift_rms", f"RMS over the {len(rows)} estimated frames vs true drift", rms, "px")])


def median_in_box(w, values, box):
    """Upper median of a height map (row-major values, width w) inside box (x, y, w, h)."""
    x, y, bw, bh = (int(round(v)) for v in box)
    roi = sorted(values[j * w + i] for j in range(y, y + bh) for i in range(x, x + bw))
    return roi[len(roi) // 2] if roi else None


def step_depth(d):
    if not d.has_task("depth"):
        return d.skip("gripper-to-part depth", "depth", "task not available in this build")
    r = d.run_task("depth")
    path = os.path.join(d.out, "depth_true_height_um.tiff")
    t = d.truth(height_map=path)
    z = d.metric(r, "z_io_um")
    boxes = [[d.metric(r, f"region{k}_{c}") for c in "xywh"] for k in (1, 2)]
    err = None
    if z is not None and all(None not in b for b in boxes):
        # The true heights under the two regions the task focused (as tests/integration/tasks_focus.cpp).
        w, _, hm = read_float_tiff(path)
        z1, z2 = (median_in_box(w, hm, b) for b in boxes)
        if None not in (z1, z2):
            err = abs(z - abs(z1 - z2))
            print(f"    Z_io {z:.1f} um, true {abs(z1 - z2):.1f} um (regions at {z1:.1f} and {z2:.1f} um)", flush=True)
    d.record("gripper-to-part depth", "depth", r,
             [score("depth", "|Z_io - true height difference of the two regions|", err, "um",
                    per=float(t.get("depth_of_focus_um", 0)))])


def step_shape(d):
    if not d.has_task("shape-from-focus"):
        return d.skip("shape from focus", "shape-from-focus", "task not available in this build")
    # A stack spanning both heights of the scene (the stage at WD 10 mm, the gripper 3 mm above
    # it), 300 um a step, aperture 100 um, at 300x as in the thesis (docs/tasks.md).
    mag = d.get("magnification")
    d.set("magnification", 300)
    try:
        r = d.run_task("shape-from-focus", wd_min_mm=6.7, wd_max_mm=10.3, images=13, aperture_um=100.0)
        path = os.path.join(d.out, "shape_true_height_um.tiff")
        t = d.truth(height_map=path)
    finally:
        d.set("magnification", mag)
    est = os.path.join(r.get("run_dir", ""), "height_um.tiff")
    rms, step = None, d.metric(r, "wd_step_um")
    wd_max = d.metric(r, "wd_max_mm")
    if os.path.exists(est) and wd_max is not None:
        w, h, truth = read_float_tiff(path)
        we, he, height = read_float_tiff(est)
        if (w, h) == (we, he):
            # Compared as focal WDs, no offset removed: the task's heights are upwards from the plane
            # focused at the stack's largest WD, the truth's from the stage reference.
            spec_wd_um, wd_max_um = float(t["specimen_wd_mm"]) * 1000, wd_max * 1000
            rms = math.sqrt(sum(((wd_max_um - he_) - (spec_wd_um - tr)) ** 2 for he_, tr in zip(height, truth)) / len(truth))
        else:
            print(f"    height map {we}x{he} px, truth {w}x{h} px", flush=True)
    d.record("shape from focus", "shape-from-focus", r,
             [score("shape", "height map RMS vs the true height map", rms, "um", per=step)])


def step_teach(d):
    rc, _, err = d.cli_run("stage", "move", "40", "40", "--unit", "V")
    if rc != 0:
        raise RuntimeError(f"stage move 40 40 failed: {err.strip()}")
    r = d.run_task("calibrate-stage", step_um=4)
    rot = d.metric(r, "rotation_deg")
    t = d.truth()
    err = None
    if rot is not None and "stage_rotation_deg" in t:
        # Signed, in the task's convention (angle of the stage x axis on screen, counter-clockwise
        # positive with y down): the simulator turns the stage axes by stage_rotation_deg and the
        # image by image_rotation_deg, both from x towards y, so the content moves along
        # stage_rotation - image_rotation, which on a y-down screen is minus that angle.
        true_rot = float(t["image_rotation_deg"]) - float(t["stage_rotation_deg"])
        err = abs(rot - true_rot)
        print(f"    stage x axis on screen: {rot:.3f} deg, true {true_rot:.3f} deg", flush=True)
    d.record("calibrate stage (cVp)", "calibrate-stage", r,
             [score("rotation", "|stage x axis angle - true angle| (signed)", err, "deg")])
    # The operator records I* once the platform has crept to rest after the moves; the taught
    # position is the true stage position read as teach returns, a simulated second or two after
    # I* was scanned (the clock runs on during the CLI calls): a minute after the 40 um approach
    # the platform creeps about 0.005 px/s, 0.02 px/s after 15 s.
    wait_sim_s(d, 60.0)
    r = d.run_task("teach")
    d.teach_truth = d.truth() if r.get("state") == "TASK_STATE_SUCCEEDED" else None
    d.record("teach desired image", "teach", r, [], "records I*; the servo steps score the return to it", scored=False)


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
    t_star = d.teach_truth  # where the stage was when I* was taught
    if t_star is None:
        raise RuntimeError("no taught position to servo back to (teach failed)")
    rc, _, err = d.cli_run("stage", "move", "52", "34", "--unit", "V")
    if rc != 0:
        raise RuntimeError(f"stage move failed: {err.strip()}")
    t_start = d.truth()
    r = d.run_task(task)
    t_end = d.truth()
    # Nothing corrects the creep once the task has returned: scored again 1 s of simulated time later.
    t_later = wait_sim_s(d, 1.0)
    start_px = stage_px(t_start, t_star)
    errors = [score(f"servo_{method}", f"|true stage - stage at teach| at return (start {start_px:.1f} px away)",
                    stage_px(t_end, t_star), "px"),
              score(f"servo_{method}", "same, 1 s (simulated) after return", stage_px(t_later, t_star), "px")]
    residual = d.metric(r, "residual_px")
    if residual is not None:
        errors.append(score(f"servo_{method}", "residual the task measured by image 1 s after converging",
                            residual, "px"))
    d.record(f"servo ({method})", task, r, errors)


# The World's truth "handling" section (common/src/sim/include/semservo/sim/handling.hpp,
# HandlingTruth): parts in the specimen frame (stage coordinates), so a part's start plus the
# task's (target_dx_um, target_dy_um) is where it must end, whatever the stage did meanwhile.
PART_RESTING = "on_substrate"


def handling_parts(truth):
    """The parts of the truth's "handling" section by id, or None when it has none."""
    h = truth.get("handling") if isinstance(truth, dict) else None
    parts = h.get("parts") if isinstance(h, dict) else None
    if not isinstance(parts, list) or not parts:
        return None
    return {int(p.get("id", i)): p for i, p in enumerate(parts)}


def square_angle_error_deg(a_deg, b_deg):
    """|a - b| modulo 90 deg: a square part turned by 90 deg is the same placement."""
    d = (a_deg - b_deg) % 90.0
    return min(d, 90.0 - d)


def finger_angle_deg(truth):
    """The fingers' angle in the truth's part frame (the task's default target rotation: the
    parallel jaws square the part to it): the handling section's finger_angle_deg where it gives
    one, else the simulator's geometry (common/src/sim/include/semservo/sim/handling_model.hpp):
    the fingers lie along the chamber's y axis, and a part's truth rotation is its chamber
    rotation minus the stage rotation, so squared by the jaws it reads -stage_rotation_deg."""
    if not isinstance(truth, dict):
        return None
    h = truth.get("handling")
    v = h.get("finger_angle_deg") if isinstance(h, dict) else None
    if isinstance(v, (int, float)):
        return float(v)
    phi = truth.get("stage_rotation_deg")
    return -float(phi) if isinstance(phi, (int, float)) else None


def score_pick_and_place(before, after, target_dx_um, target_dy_um, target_rotation_deg=None, max_force_un=8.0):
    """Scores a pick-and-place run by truth alone: `before` and `after` are truth_json read
    before the task started and after it ended. The part placed is the one that moved most; its
    centre must end at its start plus the target displacement (LIMITS["placement"]) and its
    rotation at target_rotation_deg, or at the fingers' angle when that is None
    (LIMITS["placement_angle"]); the largest true finger force must stay within max_force_un,
    nothing may be left wrong (LIMITS["placement_left"]) and the run must take at most 10 minutes
    of the truth's clock (LIMITS["placement_time"]). Returns (errors, notes)."""
    b, a = handling_parts(before), handling_parts(after)
    if b is None or a is None or not set(b) & set(a):
        why = "the truth has no handling section (specimen \"handling\"?)"
        return ([score("placement", "|part centre - target| (truth)", None, "um"),
                 score("placement_angle", "|part rotation - target| mod 90 deg (truth)", None, "deg")], [why])
    common = sorted(set(b) & set(a))
    moved = {i: math.hypot(float(a[i]["x_um"]) - float(b[i]["x_um"]), float(a[i]["y_um"]) - float(b[i]["y_um"]))
             for i in common}
    pid = max(common, key=lambda i: moved[i])
    start, end = b[pid], a[pid]
    tx, ty = float(start["x_um"]) + target_dx_um, float(start["y_um"]) + target_dy_um
    pos_err = math.hypot(float(end["x_um"]) - tx, float(end["y_um"]) - ty)
    rot_target = target_rotation_deg if target_rotation_deg is not None else finger_angle_deg(after)
    rot_err = None if rot_target is None else square_angle_error_deg(float(end["rotation_deg"]), rot_target)
    notes = [f"part {pid} from ({float(start['x_um']):.2f}, {float(start['y_um']):.2f}) um, "
             f"{float(start['rotation_deg']):.2f} deg to ({float(end['x_um']):.2f}, {float(end['y_um']):.2f}) um, "
             f"{float(end['rotation_deg']):.2f} deg; target ({tx:.2f}, {ty:.2f}) um, "
             + ("rotation not known" if rot_target is None else f"{rot_target:.2f} deg")]
    h = after.get("handling", {})
    wrong = []
    for i in common:
        if a[i].get("state", PART_RESTING) != PART_RESTING:
            wrong.append(f"part {i} {a[i].get('state')}")
        if i != pid and moved[i] > LIMITS["placement"][0]:
            wrong.append(f"part {i} moved {moved[i]:.2f} um")
    collisions = [e for e in h.get("events", []) if isinstance(e, dict) and e.get("kind") == "collision"]
    if collisions or h.get("collision"):
        wrong.append(f"{max(1, len(collisions))} finger collision(s)")
    notes += wrong
    max_force = h.get("max_finger_force_un")
    max_force = float(max_force) if isinstance(max_force, (int, float)) else None
    errors = [score("placement", "|part centre - target| (truth)", pos_err, "um"),
              score("placement_angle", "|part rotation - target| mod 90 deg (truth)", rot_err, "deg"),
              score("placement_force", "largest true finger force", max_force, "uN", per=max_force_un),
              score("placement_left", "parts left held/stuck/dropped or disturbed, collisions", float(len(wrong)),
                    "parts")]
    # The truth's clock: the simulated seconds between the two readings (issue L: within 10 minutes).
    t0, t1 = before.get("time_s"), after.get("time_s")
    took = float(t1) - float(t0) if isinstance(t0, (int, float)) and isinstance(t1, (int, float)) else None
    errors.append(score("placement_time", "simulated time of the run (truth clock)", took, "s"))
    return errors, notes


def step_pick_and_place(d, target_dx_um=20.0, target_dy_um=0.0):
    if not d.has_task("pick-and-place"):
        return d.skip("pick and place", "pick-and-place", "task not available in this build")
    before = d.truth()
    r = d.run_task("pick-and-place", timeout_s=600, target_dx_um=target_dx_um, target_dy_um=target_dy_um)
    after = d.truth()
    params = {}
    pj = os.path.join(r.get("run_dir", ""), "params.json")
    if os.path.exists(pj):
        params = json.load(open(pj)).get("params", {})
    rot = params.get("target_rotation_deg")
    rot = float(rot) if isinstance(rot, (int, float)) and math.isfinite(rot) else None
    max_force = float(params.get("max_force_un", 8.0))
    errors, notes = score_pick_and_place(before, after, target_dx_um, target_dy_um, rot, max_force)
    for n in notes:
        print(f"    {n}", flush=True)
    placement = os.path.join(r.get("run_dir", ""), "placement.json")
    if os.path.exists(placement):
        p = json.load(open(placement))
        print(f"    the task measured by image: error {p.get('error_um', float('nan')):.3f} um, "
              f"{p.get('angle_error_deg', float('nan')):.3f} deg", flush=True)
    sim_s = d.metric(r, "sim_s")
    if sim_s is not None:
        print(f"    {sim_s:.1f} s of simulated time ({LIMITS['placement_time'][0]:g} s allowed)", flush=True)
    d.record("pick and place", "pick-and-place", r, errors, "; ".join(notes[1:]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--build", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--phase", action="append", default=[],
                    help="run only this phase (repeatable; default: all), e.g. --phase pick-and-place")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    cli = os.path.join(a.build, "tools", "semservo", "semservo")
    d = Demo(cli, "", a.out)
    phases = [
        ("gold", 'specimen = "gold_on_carbon"\ndrift = "strong"\n', {"width": 256, "height": 256, "dwell_ns": 4000},
         False, (step_quality, step_autofocus, step_drift)),
        ("fast-scan", 'specimen = "gold_on_carbon"\ndrift = "none"\n[sim.artefacts]\npreset = "fast_scan_real_detector"\n',
         {"width": 512, "height": 512, "dwell_ns": 360}, False, (step_quality_fast_scan,)),
        ("stig", 'specimen = "gold_on_carbon"\ndrift = "none"\nastigmatism = "visible_10kx"\n',
         {"width": 256, "height": 256, "dwell_ns": 2000}, False, (step_autostigmate,)),
        ("gripper", 'specimen = "gripper_over_parts"\ndrift = "none"\n',
         {"width": 256, "height": 256, "dwell_ns": 10000}, False, (step_depth, step_shape)),
        ("servo", 'specimen = "microparts"\ndrift = "none"\nmagnification = 300\n', {"width": 512, "height": 512, "dwell_ns": 1440},
         True, (step_teach, lambda d: step_servo(d, "fourier"), lambda d: step_servo(d, "photometric"))),
        # semservo as the scan generator: the simulated DAQ plays the waveform (scan coils with a
        # 20 us lag, hence the 200 us line settle), the RemCon32 driver sets the lens.
        ("external-scan", 'specimen = "gold_on_carbon"\ndrift = "none"\n', {"width": 256, "height": 256, "dwell_ns": 2000},
         True, (lambda d: step_autofocus(d, "autofocus (external scan + RemCon32)"),), {"settle_us": 200}),
        # Micro-handling (issue L): silicon parts on a substrate, the FT-G32 gripper on the MM3A
        # above them; pick one, carry it 20 um along stage x, place it, scored by the truth.
        # 256 px at 2 us dwell, the operating point of tests/integration/tasks_pick_place.cpp.
        ("pick-and-place", 'specimen = "handling"\ndrift = "none"\n', {"width": 256, "height": 256, "dwell_ns": 2000},
         True, (step_pick_and_place,)),
    ]
    unknown = set(a.phase) - {p[0] for p in phases}
    if unknown:
        sys.exit(f"demo_tasks.py: no phase {', '.join(sorted(unknown))} (phases: {', '.join(p[0] for p in phases)})")
    for name, sim_toml, sets, fakes, steps, *external in phases:
        if a.phase and name not in a.phase:
            continue
        print(f"\n== phase '{name}'", flush=True)
        daemons = None
        try:
            daemons = Daemons(a.build, a.out, name, sim_toml, sets, fakes, *external)
            d.server = daemons.server
            daemons.wait_frames(d)
            for step in steps:
                try:
                    step(d)
                except Exception as e:  # a step that cannot run is a failed step, not a crash
                    label = getattr(step, "__name__", "")
                    label = f"{name}: {label}" if label and label != "<lambda>" else name
                    d.steps.append({"step": label, "task": "", "status": "failed", "frames": 0, "seconds": 0,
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
