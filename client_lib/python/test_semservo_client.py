#!/usr/bin/env python3
"""End-to-end test of the Python client against a running daemon pair (started here)."""
import argparse
import os
import subprocess
import sys
import tempfile
import time
import unittest

ARGS = None


def write_key(path, key_id, role):
    with open(path, "w") as f:
        f.write(f'[[key]]\nid = "{key_id}"\nrole = "{role}"\nsecret = "{os.urandom(32).hex()}"\n')
    os.chmod(path, 0o600)
    with open(path) as f:
        return f.read()


def wait_port(path, proc, what, timeout=15):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode}")
        if os.path.exists(path) and open(path).read().strip():
            return int(open(path).read().strip())
        time.sleep(0.05)
    raise RuntimeError(f"{what} did not start within {timeout} s")


class DaemonPair(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory(prefix="semservo-py-")
        d = cls.tmp.name
        cls.keys = {}
        creds = ""
        for key_id, role in (("ops", "operator"), ("watcher", "viewer"), ("link", "operator")):
            p = os.path.join(d, f"{key_id}.key")
            creds += write_key(p, key_id, role) + "\n"
            cls.keys[key_id] = p
        with open(os.path.join(d, "credentials.toml"), "w") as f:
            f.write(creds)
        os.chmod(os.path.join(d, "credentials.toml"), 0o600)
        cfg = os.path.join(d, "semservo.toml")
        with open(cfg, "w") as f:
            # A 1 MiB message limit on both daemons, so a 2048 x 1024 frame travels in line blocks.
            f.write('[auth]\ncredentials = "credentials.toml"\nkey_file = "link.key"\n[runs]\ndir = "runs"\n'
                    '[image_server]\nmax_message_mib = 1\n[control_server]\nmax_message_mib = 1\n')
        cls.procs = []
        img_port = os.path.join(d, "image.port")
        img = subprocess.Popen([ARGS.image_server, "--config", cfg, "--listen", "127.0.0.1:0", "--port-file", img_port],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        cls.procs.append(img)
        ip = wait_port(img_port, img, "image server")
        ctl_port = os.path.join(d, "control.port")
        ctl = subprocess.Popen([ARGS.control_server, "--config", cfg, "--listen", "127.0.0.1:0",
                                "--image-server", f"127.0.0.1:{ip}", "--port-file", ctl_port],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        cls.procs.append(ctl)
        cls.address = f"127.0.0.1:{wait_port(ctl_port, ctl, 'control server')}"
        cls.runs = os.path.join(d, "runs")

    @classmethod
    def tearDownClass(cls):
        for p in reversed(cls.procs):
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
        cls.tmp.cleanup()

    def client(self, key="ops"):
        from semservo_client import Client
        end = time.monotonic() + 10
        c = Client(self.address, key_file=self.keys[key])
        while c.status().frames_received == 0 and time.monotonic() < end:
            time.sleep(0.05)
        return c

    def test_status_and_grab(self):
        with self.client("watcher") as c:
            st = c.status()
            self.assertTrue(st.image_server_connected)
            header, payload = c.grab()
            self.assertEqual(len(payload), header.width * header.height * header.bit_depth // 8)

    def test_grab_new_after_set_has_the_new_settings(self):
        # Frames of 40-170 ms: a set lands inside a scan, whose frame must not answer grab --new.
        with self.client() as c:
            names = ("width", "height", "dwell_ns", "focus_step", "magnification")
            before = {n: c.get_param(n)[0].value for n in names}
            for name, value in (("width", 256), ("height", 256), ("dwell_ns", 600)):
                c.set_param(name, value)
            steps = ([("dwell_ns", 2600)], [("focus_step", 1800)], [("magnification", 20000)],
                     [("dwell_ns", 600)], [("width", 320), ("height", 192)])
            field = {"dwell_ns": "dwell_ns", "focus_step": "focus_step", "magnification": "magnification",
                     "width": "raster_width", "height": "raster_height"}
            for pair in steps:
                acks = [c.set_param(n, v) for n, v in pair]
                asked_ns = time.time_ns()
                header, payload = c.grab(wait_new=True, timeout_ms=5000)
                with self.subTest(pair=pair):
                    for n, v in pair:
                        self.assertEqual(getattr(header, field[n]), v)
                    self.assertGreaterEqual(header.sequence, max(a.effective_from_sequence for a in acks))
                    self.assertGreaterEqual(header.settings_generation, max(a.settings_generation for a in acks))
                    self.assertGreaterEqual(header.scan_start_ns, asked_ns)
            self.assertEqual((header.width, header.height), (320, 192))
            self.assertEqual(len(payload), 320 * 192)
            for n, v in before.items():
                c.set_param(n, v.number if v.WhichOneof("kind") == "number" else v.integer)

    def test_grab_frame_over_the_message_limit(self):
        with self.client() as c:
            before = {n: c.get_param(n)[0].value.integer for n in ("width", "height")}
            c.set_param("width", 2048)
            c.set_param("height", 1024)
            try:
                header, payload = c.grab(wait_new=True, timeout_ms=15000)
                self.assertEqual((header.width, header.height), (2048, 1024))
                self.assertEqual(len(payload), 2048 * 1024 * header.bit_depth // 8)
                self.assertGreater(len(set(payload[::4099])), 10)  # an image, not zeros
                self.assertEqual(bytes(payload[2048 * 1000:2048 * 1001]) != bytes(2048), True)
            finally:
                for n, v in before.items():
                    c.set_param(n, v)

    def test_quality_monitor_with_progress(self):
        from semservo_client import state_name
        seen = []
        with self.client() as c:
            r = c.run("quality-monitor", frames=5, timeout=30, on_progress=seen.append)
        self.assertEqual(state_name(r.state), "succeeded")
        self.assertEqual(r.frames_used, 5)
        self.assertEqual(len([p for p in seen if p.frame_sequence]), 5)
        self.assertTrue(os.path.exists(os.path.join(r.run_dir, "summary.json")))
        self.assertEqual(os.path.dirname(r.run_dir), self.runs)

    def test_cancel(self):
        from semservo_client import state_name
        with self.client() as c:
            s = c.start("quality-monitor", frames=0)
            # Cancel once the run has used a frame (a fixed sleep was too short on a loaded machine).
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                if any(p.run_id == s.run_id and p.frame_sequence for p in c.task_status(s.run_id)):
                    break
                time.sleep(0.05)
            c.cancel(s.run_id)
            r = c.wait(s.run_id, timeout=10)
        self.assertEqual(state_name(r.state), "cancelled")
        self.assertGreater(r.frames_used, 0)

    def test_roles_and_bad_requests(self):
        from semservo_client import SemservoError
        with self.client("watcher") as c:
            with self.assertRaises(SemservoError) as e:
                c.start("quality-monitor", frames=1)
            self.assertEqual(e.exception.code, "PERMISSION_DENIED")
            with self.assertRaises(SemservoError) as e:
                c.device("stage", "move", [10.0])
            self.assertEqual(e.exception.code, "PERMISSION_DENIED")
        with self.client() as c:
            with self.assertRaises(SemservoError) as e:
                c.start("no-such-task")
            self.assertEqual(e.exception.code, "NOT_FOUND")
            with self.assertRaises(SemservoError) as e:
                c.start("quality-monitor", frames=-3)
            self.assertEqual(e.exception.code, "OUT_OF_RANGE")
            with self.assertRaises(SemservoError) as e:
                c.device("stage", "read")
            self.assertEqual(e.exception.code, "UNAVAILABLE")  # no stage configured here

    def test_wrong_key_and_readable_key_file(self):
        from semservo_client import Client, SemservoError
        bad = os.path.join(self.tmp.name, "forged.key")
        write_key(bad, "ops", "operator")
        with self.assertRaises(SemservoError) as e:
            Client(self.address, key_file=bad)
        self.assertEqual(e.exception.code, "UNAUTHENTICATED")
        os.chmod(bad, 0o644)
        with self.assertRaises(SemservoError) as e:
            Client(self.address, key_file=bad)
        self.assertIn("chmod 600", e.exception.reason)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--image-server", required=True)
    ap.add_argument("--control-server", required=True)
    ap.add_argument("--python-path", required=True)
    ARGS, rest = ap.parse_known_args()
    sys.path.insert(0, ARGS.python_path)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    unittest.main(argv=[sys.argv[0]] + rest, verbosity=2)
