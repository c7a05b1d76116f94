#!/usr/bin/env python3
"""Client.pick_and_place() against a fake control server (a socket speaking the wire format,
started here): the parameters it sends, the progress it passes on, the placement and force
trace it returns from the run directory or the result metrics, and a failure's phase and reason.
With --cli, the same fake behind `semservo run pick-and-place`: its progress lines carry the
phase, its result the failing phase, the placement and the run's files, and --json the
placement. The task itself is tested against the simulator elsewhere (scripts/demo)."""
import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import unittest

ARGS = None


class FakeControlServer:
    """Accepts one client at a time: answers Hello without a challenge, records each
    task_request, answers task_started, then sends the scripted progress and result."""

    def __init__(self, script):
        from semservo.v1 import envelope_pb2
        self.pb = envelope_pb2
        self.script = script  # fn(request, run_dir) -> (list of TaskProgress, TaskResult) or a Status
        self.requests = []
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self.sock.getsockname()[1]}"
        self.run_dir = tempfile.mkdtemp(prefix="semservo-pp-")
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def close(self):
        self.sock.close()

    def _recv(self, conn, n):
        buf = b""
        while len(buf) < n:
            chunk = conn.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def _send(self, conn, env):
        data = env.SerializeToString()
        conn.sendall(struct.pack("<I", len(data)) + data)

    def _serve(self):
        try:
            while True:
                conn, _ = self.sock.accept()
                threading.Thread(target=self._session, args=(conn,), daemon=True).start()
        except OSError:
            return

    def _session(self, conn):
        pb = self.pb
        try:
            while True:
                (n,) = struct.unpack("<I", self._recv(conn, 4))
                env = pb.Envelope()
                env.ParseFromString(self._recv(conn, n))
                body = env.WhichOneof("body")
                if body == "hello":
                    r = pb.Envelope(request_id=env.request_id)
                    r.hello.protocol_version = 1
                    r.hello.min_protocol_version = 1
                    r.hello.peer_kind = "control-server"
                    self._send(conn, r)
                elif body == "task_request":
                    self.requests.append(env.task_request)
                    answer = self.script(env.task_request, self.run_dir)
                    if not isinstance(answer, tuple):  # a refusal
                        r = pb.Envelope(request_id=env.request_id)
                        r.status.CopyFrom(answer)
                        self._send(conn, r)
                        continue
                    progress, result = answer
                    r = pb.Envelope(request_id=env.request_id)
                    r.task_started.run_id = "run-1"
                    r.task_started.task = env.task_request.task
                    r.task_started.run_dir = self.run_dir
                    self._send(conn, r)
                    for p in progress:
                        e = pb.Envelope()
                        e.task_progress.CopyFrom(p)
                        self._send(conn, e)
                    e = pb.Envelope()
                    e.task_result.CopyFrom(result)
                    self._send(conn, e)
        except (OSError, ConnectionError):
            conn.close()


def progress(phase_index, message, **metrics):
    from semservo.v1 import task_pb2
    p = task_pb2.TaskProgress(run_id="run-1", task="pick-and-place", state=task_pb2.TASK_STATE_RUNNING,
                              iteration=phase_index, message=message, fraction=phase_index / 7)
    p.metrics["phase"] = phase_index
    for k, v in metrics.items():
        p.metrics[k] = v
    return p


def result(state, reason="", run_dir="", **metrics):
    from semservo.v1 import task_pb2
    r = task_pb2.TaskResult(run_id="run-1", task="pick-and-place", state=state, run_dir=run_dir)
    r.status.reason = reason
    for k, v in metrics.items():
        r.metrics[k] = v
    return r


def value_of(v):
    kind = v.WhichOneof("kind")
    return getattr(v, kind)


class PickAndPlace(unittest.TestCase):
    def serve(self, script):
        server = FakeControlServer(script)
        self.addCleanup(server.close)
        return server

    def test_parameters_progress_placement_and_force_trace(self):
        from semservo.v1 import task_pb2
        from semservo_client import Client

        def script(req, run_dir):
            placement = {"dx_um": 19.8, "dy_um": 0.3, "angle_deg": 0.4, "error_um": 0.36,
                         "angle_error_deg": 0.4, "target_dx_um": 19.8, "target_dy_um": 0.0}
            with open(os.path.join(run_dir, "placement.json"), "w") as f:
                json.dump(placement, f)
            with open(os.path.join(run_dir, "force.csv"), "w") as f:
                f.write("t_s,phase,force_un\n0.5,grasp,1.25\n0.7,grasp,4.02\n1.9,release,0.1\n")
            steps = [progress(1, "locate: part at (120, 80) px", part_x_px=120, part_y_px=80),
                     progress(4, "grasp: closing", force_un=4.02),
                     progress(7, "verify: placed", error_um=0.36)]
            return steps, result(task_pb2.TASK_STATE_SUCCEEDED, run_dir=run_dir, error_um=0.36)

        server = self.serve(script)
        seen = []
        with Client(server.address) as c:
            pp = c.pick_and_place(target_dx_um=19.8, target_dy_um=0, grip_force_un=4.0, part_roi=(100, 60, 40, 40),
                                  release_strategy="wipe", target_rotation_deg=None, on_progress=seen.append,
                                  timeout=10)
        req = server.requests[0]
        self.assertEqual(req.task, "pick-and-place")
        sent = {k: value_of(v) for k, v in req.params.items()}
        self.assertEqual(sent, {"target_dx_um": 19.8, "target_dy_um": 0, "grip_force_un": 4.0,
                                "part_roi": "100,60,40,40", "release_strategy": "wipe"})
        self.assertNotIn("target_rotation_deg", sent)  # None: the task's default (the fingers' angle)
        self.assertEqual([p.message.split(":")[0] for p in seen], ["locate", "grasp", "verify"])
        self.assertTrue(pp.ok)
        self.assertEqual(pp.state, "succeeded")
        self.assertIsNone(pp.phase)
        self.assertEqual(pp.run_dir, server.run_dir)
        self.assertAlmostEqual(pp.placement["error_um"], 0.36)
        self.assertAlmostEqual(pp.placement["dx_um"], 19.8)
        self.assertEqual(pp.force_trace, [(0.5, "grasp", 1.25), (0.7, "grasp", 4.02), (1.9, "release", 0.1)])

    def test_failure_names_its_phase_and_placement_from_metrics(self):
        from semservo.v1 import task_pb2
        from semservo_client import Client

        def script(req, run_dir):
            # A run directory this client cannot read (another machine): the metrics stand in.
            return ([progress(5, "carry: part tracked", error_um=12.0)],
                    result(task_pb2.TASK_STATE_FAILED, "carry: part lost from the gripper at 8.1 um from the target",
                           run_dir="/nonexistent/run-1", dx_um=11.9, dy_um=0.2, error_um=8.1))

        server = self.serve(script)
        with Client(server.address) as c:
            pp = c.pick_and_place(timeout=10)
        self.assertEqual(dict(server.requests[0].params), {})  # every parameter at its default
        self.assertFalse(pp.ok)
        self.assertEqual(pp.state, "failed")
        self.assertEqual(pp.phase, "carry")
        self.assertEqual(pp.reason, "part lost from the gripper at 8.1 um from the target")
        self.assertEqual(pp.placement, {"dx_um": 11.9, "dy_um": 0.2, "error_um": 8.1})
        self.assertIsNone(pp.force_trace)
        self.assertIn("in carry", repr(pp))

    def test_no_placement_when_the_run_ended_before_measuring(self):
        from semservo.v1 import task_pb2
        from semservo_client import Client

        def script(req, run_dir):
            return [], result(task_pb2.TASK_STATE_CANCELLED, "cancelled by the operator", run_dir="/nonexistent")

        server = self.serve(script)
        with Client(server.address) as c:
            pp = c.pick_and_place(timeout=10)
        self.assertEqual(pp.state, "cancelled")
        self.assertIsNone(pp.phase)  # "cancelled by the operator" names no phase
        self.assertIsNone(pp.placement)

    def test_refused_start_raises(self):
        from semservo.v1 import status_pb2
        from semservo_client import Client, SemservoError

        def script(req, run_dir):
            return status_pb2.Status(code=status_pb2.INVALID_ARGUMENT,
                                     reason="task pick-and-place has no parameter 'grip_force'")

        server = self.serve(script)
        with Client(server.address) as c:
            with self.assertRaises(SemservoError) as e:
                c.pick_and_place(grip_force=4, timeout=10)
        self.assertEqual(e.exception.code, "INVALID_ARGUMENT")


class Cli(unittest.TestCase):
    def setUp(self):
        if not ARGS.cli:
            self.fail("--cli SEMSERVO_BINARY not given")

    def serve_failed_carry(self):
        from semservo.v1 import task_pb2

        def script(req, run_dir):
            with open(os.path.join(run_dir, "placement.json"), "w") as f:
                json.dump({"dx_um": 19.8, "dy_um": 0.3, "angle_deg": 0.4, "error_um": 0.36,
                           "angle_error_deg": 0.4, "target_dx_um": 20, "target_dy_um": 0}, f)
            with open(os.path.join(run_dir, "force.csv"), "w") as f:
                f.write("t_s,phase,force_un\n0.5,grasp,4.0\n")
            os.makedirs(os.path.join(run_dir, "phases"), exist_ok=True)
            return ([progress(4, "grasp: holding", force_un=4.02, rel_x_um=0.1, part_x_px=120),
                     progress(5, "carry: tracking", force_un=3.9, error_um=8.1)],
                    result(task_pb2.TASK_STATE_FAILED, "carry: part lost from the gripper 8.1 um from the target",
                           run_dir=run_dir))

        server = FakeControlServer(script)
        self.addCleanup(server.close)
        return server

    def cli(self, server, *args):
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEMSERVO_")}
        return subprocess.run([ARGS.cli, "--server", server.address, "run", "pick-and-place", "--wait",
                               "-p", "target_dx_um=20", *args], capture_output=True, text=True, timeout=30, env=env)

    def test_text(self):
        server = self.serve_failed_carry()
        p = self.cli(server)
        self.assertEqual(p.returncode, 1, p.stderr)  # failed
        lines = p.stdout.splitlines()
        carry = [ln for ln in lines if "[e carry]" in ln]
        self.assertEqual(len(carry), 1, p.stdout)
        # The force and relative position first, the phase shown as the tag, not as a metric.
        grasp = next(ln for ln in lines if "[d grasp]" in ln)
        self.assertIn("it 4 force_un=4.02 rel_x_um=0.1 part_x_px=120 | grasp: holding", grasp)
        self.assertNotIn("phase=", grasp)
        self.assertIn("  failed in phase          e carry: part lost from the gripper 8.1 um from the target", lines)
        self.assertIn("  placement                part moved (19.80, 0.30) um, at 0.40 deg; target (20, 0) um: "
                      "off by 0.36 um, 0.40 deg", lines)
        self.assertIn(f"  phase frames             {os.path.join(server.run_dir, 'phases')}", lines)
        self.assertIn(f"  force trace              {os.path.join(server.run_dir, 'force.csv')}", lines)
        self.assertEqual(dict((k, value_of(v)) for k, v in server.requests[0].params.items()), {"target_dx_um": 20})

    def test_json(self):
        server = self.serve_failed_carry()
        p = self.cli(server, "--json")
        self.assertEqual(p.returncode, 1, p.stderr)
        events = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
        res = [e for e in events if e.get("event") == "result"]
        self.assertEqual(len(res), 1, p.stdout)
        self.assertFalse(res[0]["ok"])
        self.assertAlmostEqual(res[0]["placement"]["error_um"], 0.36)
        self.assertEqual(res[0]["result"]["status"]["reason"][:7], "carry: ")


class CliRunsShow(unittest.TestCase):
    def test_runs_show_lists_placement_force_and_phase_frames(self):
        if not ARGS.cli:
            self.fail("--cli SEMSERVO_BINARY not given")
        root = tempfile.mkdtemp(prefix="semservo-runs-")
        run_id = "20261224-210000000-0001-pick-and-place"
        d = os.path.join(root, run_id)
        os.makedirs(os.path.join(d, "phases"))
        with open(os.path.join(d, "params.json"), "w") as f:
            json.dump({"run_id": run_id, "task": "pick-and-place", "params": {"target_dx_um": 20}, "started": "x"}, f)
        with open(os.path.join(d, "summary.json"), "w") as f:
            json.dump({"state": "succeeded", "status": {"reason": ""}, "frames_used": 90, "wall_s": 12.5,
                       "metrics": {"error_um": 0.21}}, f)
        with open(os.path.join(d, "placement.json"), "w") as f:
            json.dump({"dx_um": 20.1, "dy_um": -0.2, "angle_deg": 0.1, "error_um": 0.21,
                       "angle_error_deg": 0.1, "target_dx_um": 20, "target_dy_um": 0}, f)
        with open(os.path.join(d, "force.csv"), "w") as f:
            f.write("t_s,phase,force_un\n")
        for name in ("2_align.png", "1_locate.png"):
            open(os.path.join(d, "phases", name), "wb").close()
        p = subprocess.run([ARGS.cli, "runs", "show", "pick-and", "--dir", root], capture_output=True, text=True,
                           timeout=30)
        self.assertEqual(p.returncode, 0, p.stderr)
        lines = p.stdout.splitlines()
        self.assertIn("placement  part moved (20.10, -0.20) um, at 0.10 deg; target (20, 0) um: off by 0.21 um, "
                      "0.10 deg", lines)
        self.assertIn(f"force      {os.path.join(d, 'force.csv')}", lines)
        phases = [ln for ln in lines if ln.startswith("phase ")]
        self.assertEqual(phases, [f"phase      {os.path.join(d, 'phases', n)}" for n in ("1_locate.png", "2_align.png")])


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--python-path", required=True)
    ap.add_argument("--cli", help="the semservo CLI binary (for the Cli tests)")
    ARGS, rest = ap.parse_known_args()
    sys.path.insert(0, ARGS.python_path)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    unittest.main(argv=[sys.argv[0]] + rest, verbosity=2)
