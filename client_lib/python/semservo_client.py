"""Python client for the semservo control server, built on the same protobuf definitions.

Wire format: [u32 little-endian length][semservo.v1.Envelope]. The session starts with a Hello
exchange; when the server's Hello carries an auth challenge, the client proves it holds a
pre-shared key with HMAC-SHA256(secret, server_nonce || client_nonce || key_id). With
tls_ca_file (or $SEMSERVO_TLS_CA) the link runs inside TLS 1.2+, the server's certificate checked
against that file and the host name (docs/protocol.md, "TLS").

The generated modules (semservo/v1/*_pb2.py) come from the build (BUILD/python); point
SEMSERVO_PYTHON_PATH or sys.path at that folder.

    from semservo_client import Client
    with Client("127.0.0.1:7002", key_file="ops.key") as c:
        print(c.status().frames_received)
        result = c.run("quality-monitor", frames=10, on_progress=print)
        pp = c.pick_and_place(target_dx_um=20, target_dy_um=0, on_progress=print)
        print(pp.ok, pp.phase, pp.reason, pp.placement)
"""

import csv
import hashlib
import hmac
import json
import os
import queue
import select
import socket
import ssl
import stat
import struct
import sys
import threading
import time

if os.environ.get("SEMSERVO_PYTHON_PATH"):
    sys.path.insert(0, os.environ["SEMSERVO_PYTHON_PATH"])

from semservo.v1 import envelope_pb2, params_pb2, status_pb2, task_pb2, device_pb2  # noqa: E402

__all__ = ["Client", "PickAndPlaceResult", "SemservoError", "load_key", "PICK_AND_PLACE_PHASES"]

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 64 << 20
MAX_FRAME_BYTES = 1 << 30  # largest frame reassembled from line blocks (16384 x 16384 16-bit twice)


class SemservoError(Exception):
    """A refusal or failure with the server's code name (e.g. PERMISSION_DENIED) and reason."""

    def __init__(self, code, reason):
        super().__init__(f"{code}: {reason}")
        self.code = code
        self.reason = reason


def load_key(path, key_id=None):
    """Reads (key_id, secret bytes) from a semservo key file, refusing one others can read."""
    mode = os.stat(path).st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SemservoError("PERMISSION_DENIED",
                            f"key file {path} is accessible by group or others (mode {stat.S_IMODE(mode):04o});"
                            f" run `chmod 600 {path}`")
    import tomllib
    with open(path, "rb") as f:
        doc = tomllib.load(f)
    for k in doc.get("key", []):
        if key_id is None or k.get("id") == key_id:
            return k["id"], bytes.fromhex(k["secret"])
    raise SemservoError("NOT_FOUND", f"key file {path}: no key with id '{key_id}'")


def _value(v):
    out = params_pb2.Value()
    if isinstance(v, bool):
        out.flag = v
    elif isinstance(v, int):
        out.integer = v
    elif isinstance(v, float):
        out.number = v
    else:
        out.text = str(v)
    return out


def _raise_if_status(env):
    if env.WhichOneof("body") == "status" and env.status.code != status_pb2.OK:
        raise SemservoError(status_pb2.Code.Name(env.status.code), env.status.reason)
    return env


# The phases of pick-and-place in order: a progress message starts with the phase's name, its
# `phase` metric is the 1-based index here, and a failure's reason reads "<phase>: <reason>".
PICK_AND_PLACE_PHASES = ("locate", "align", "approach", "grasp", "carry", "release", "verify")
PLACEMENT_KEYS = ("dx_um", "dy_um", "angle_deg", "error_um", "angle_error_deg", "target_dx_um", "target_dy_um")


class PickAndPlaceResult:
    """What pick_and_place() returns: the TaskResult, the placement the task measured (the run
    directory's placement.json, else the result metrics of the same names; None when the run
    ended before measuring it), the phase a failure happened in and its reason, and the force
    trace (force.csv rows as (t_s, phase, force_un)) when the run directory is readable here."""

    def __init__(self, result, placement, force_trace):
        self.result = result
        self.placement = placement
        self.force_trace = force_trace
        self.state = task_pb2.TaskState.Name(result.state).replace("TASK_STATE_", "").lower()
        self.ok = result.state == task_pb2.TASK_STATE_SUCCEEDED
        reason = result.status.reason
        self.phase, self.reason = None, reason
        head, sep, rest = reason.partition(": ")
        if sep and head in PICK_AND_PLACE_PHASES:
            self.phase, self.reason = head, rest

    @property
    def run_dir(self):
        return self.result.run_dir

    def __repr__(self):
        where = f" in {self.phase}" if self.phase else ""
        return f"PickAndPlaceResult({self.state}{where}: {self.reason!r}, placement={self.placement})"


def _placement(result):
    path = os.path.join(result.run_dir, "placement.json") if result.run_dir else ""
    if path and os.path.isfile(path):
        with open(path) as f:
            return json.load(f)
    m = dict(result.metrics)
    if "error_um" in m and "dx_um" in m:
        return {k: m[k] for k in PLACEMENT_KEYS if k in m}
    return None


def _force_trace(result):
    path = os.path.join(result.run_dir, "force.csv") if result.run_dir else ""
    if not path or not os.path.isfile(path):
        return None
    with open(path, newline="") as f:
        return [(float(r["t_s"]), r["phase"], float(r["force_un"])) for r in csv.DictReader(f)]


class Client:
    """A connection to the control server. Thread safety: calls may come from several threads."""

    def __init__(self, address="127.0.0.1:7002", key_file=None, key_id=None, timeout=5.0,
                 tls_ca_file=None, tls_server_name=None):
        host, port = address.rsplit(":", 1)
        self.timeout = timeout
        self._sock = socket.create_connection((host, int(port)), timeout=timeout)
        if tls_ca_file is None:
            tls_ca_file = os.environ.get("SEMSERVO_TLS_CA")
        self._tls = bool(tls_ca_file)
        # One SSL object must not read and write at once: under TLS the reader thread and the
        # senders take turns on it (the reader waits for bytes outside the lock).
        self._io_lock = threading.Lock()
        if tls_ca_file:
            ctx = ssl.create_default_context(cafile=tls_ca_file)
            ctx.minimum_version = ssl.TLSVersion.TLSv1_2
            # A server certificate listed in place of its CA is trusted as is (pinning).
            ctx.verify_flags |= getattr(ssl, "VERIFY_X509_PARTIAL_CHAIN", 0)
            try:
                self._sock = ctx.wrap_socket(self._sock, server_hostname=tls_server_name or host.strip("[]"))
            except (ssl.SSLError, OSError) as e:
                self._sock.close()
                raise SemservoError("UNAVAILABLE", f"cannot reach control server at {address}: TLS: {e}") from e
        self._sock.settimeout(None)
        self._send_lock = threading.Lock()
        self._next_id = 1
        self._pending = {}
        self._pending_lock = threading.Lock()
        self._assembly = None  # [request_id, header, bytearray, next_row] of a frame in blocks
        self._acked = (0, 0)  # highest (effective_from_sequence, settings_generation) acknowledged
        self._runs = {}
        self._runs_cv = threading.Condition()
        self._closed = threading.Event()
        self.close_reason = None
        self._reader = threading.Thread(target=self._read_loop, daemon=True)
        self._reader.start()
        hello = envelope_pb2.Envelope()
        hello.hello.protocol_version = PROTOCOL_VERSION
        hello.hello.min_protocol_version = PROTOCOL_VERSION
        hello.hello.software = "semservo-python 0.1.0"
        hello.hello.peer_kind = "client"
        reply = _raise_if_status(self._request(hello))
        self.server_hello = reply.hello
        self.role = envelope_pb2.ROLE_UNSPECIFIED
        if reply.hello.auth_challenge:
            if key_file is None:
                key_file = os.environ.get("SEMSERVO_KEY_FILE")
            if key_file is None:
                self.close()
                raise SemservoError("UNAUTHENTICATED", "the server requires authentication and no key was given")
            kid, secret = load_key(key_file, key_id)
            nonce = os.urandom(32)
            auth = envelope_pb2.Envelope()
            auth.auth_request.key_id = kid
            auth.auth_request.client_nonce = nonce
            auth.auth_request.hmac = hmac.new(secret, reply.hello.auth_challenge + nonce + kid.encode(),
                                              hashlib.sha256).digest()
            ar = _raise_if_status(self._request(auth))
            if ar.auth_reply.status.code != status_pb2.OK:
                self.close()
                raise SemservoError(status_pb2.Code.Name(ar.auth_reply.status.code), ar.auth_reply.status.reason)
            self.role = ar.auth_reply.role
        self._beat = threading.Thread(target=self._heartbeat_loop, daemon=True)
        self._beat.start()

    # -- plumbing ---------------------------------------------------------------------------
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if not self._closed.is_set():
            self._closed.set()
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()

    def _send(self, env):
        data = env.SerializeToString()
        with self._send_lock:
            if self._tls:
                with self._io_lock:
                    self._sock.sendall(struct.pack("<I", len(data)) + data)
            else:
                self._sock.sendall(struct.pack("<I", len(data)) + data)

    def _request(self, env, timeout=None):
        q = queue.Queue(maxsize=1)
        with self._pending_lock:
            rid = self._next_id
            self._next_id += 1
            self._pending[rid] = q
        env.request_id = rid
        self._send(env)
        try:
            return q.get(timeout=timeout or self.timeout)
        except queue.Empty:
            raise SemservoError("DEADLINE_EXCEEDED", f"no reply within {timeout or self.timeout} s") from None
        finally:
            with self._pending_lock:
                self._pending.pop(rid, None)

    def _recv_exact(self, n):
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        while got < n:
            if self._tls:
                chunk = self._tls_recv(n - got)
                k = len(chunk)
                view[got:got + k] = chunk
            else:
                k = self._sock.recv_into(view[got:], n - got)
            if not k:
                raise ConnectionError("connection closed by the server")
            got += k
        return bytes(buf)

    def _tls_recv(self, m):
        while not self._closed.is_set():
            if not self._sock.pending():
                select.select([self._sock], [], [], 0.1)
            with self._io_lock:
                self._sock.settimeout(0.0)
                try:
                    return self._sock.recv(m)
                except (ssl.SSLWantReadError, ssl.SSLWantWriteError, BlockingIOError, socket.timeout):
                    pass
                finally:
                    self._sock.settimeout(None)
        raise ConnectionError("connection closed")

    def _read_loop(self):
        try:
            while not self._closed.is_set():
                (n,) = struct.unpack("<I", self._recv_exact(4))
                if n > MAX_MESSAGE_BYTES:
                    raise ConnectionError(f"message of {n} bytes exceeds the limit")
                env = envelope_pb2.Envelope()
                env.ParseFromString(self._recv_exact(n))
                body = env.WhichOneof("body")
                if body in ("frame_start", "frame_lines"):
                    env = self._assemble(env, body)
                    if env is None:
                        continue
                if env.request_id:
                    with self._pending_lock:
                        q = self._pending.get(env.request_id)
                    if q is not None:
                        q.put(env)
                        continue
                if body in ("task_progress", "task_result"):
                    msg = getattr(env, body)
                    with self._runs_cv:
                        self._runs.setdefault(msg.run_id, []).append(env)
                        self._runs_cv.notify_all()
        except (OSError, ConnectionError) as e:
            self.close_reason = str(e)
        finally:
            self._closed.set()
            # Pending requests learn why now, not at their timeout.
            with self._pending_lock:
                for q in self._pending.values():
                    e = envelope_pb2.Envelope()
                    e.status.code = status_pb2.UNAVAILABLE
                    e.status.reason = f"connection closed: {self.close_reason or 'by the server'}"
                    try:
                        q.put_nowait(e)
                    except queue.Full:
                        pass
            with self._runs_cv:
                self._runs_cv.notify_all()

    def _assemble(self, env, body):
        """Line blocks of a frame over the message limit (docs/protocol.md, "Large frames").
        Returns an Envelope holding the whole frame at its last block, else None. Only grab
        replies are kept (this client does not subscribe); one frame at a time."""
        if body == "frame_start":
            h = env.frame_start.header
            if self._assembly is not None:
                raise ConnectionError(f"frame_start for frame {h.sequence} while frame "
                                      f"{self._assembly[1].sequence} is incomplete")
            if not env.request_id:
                return None
            size = h.width * h.height * (h.bit_depth // 8)
            if h.bit_depth not in (8, 16) or not h.width or not h.height or size > MAX_FRAME_BYTES:
                raise ConnectionError(f"frame {h.sequence}: {h.width}x{h.height} at {h.bit_depth} bit "
                                      f"cannot be reassembled (limit {MAX_FRAME_BYTES} bytes)")
            self._assembly = [env.request_id, h, bytearray(size), 0]
            return None
        lines = env.frame_lines
        if self._assembly is None:
            if not env.request_id:
                return None  # a streamed frame's block: not subscribed, not kept
            raise ConnectionError(f"frame_lines for frame {lines.sequence} without its frame_start")
        rid, h, buf, next_row = self._assembly
        row_bytes = h.width * (h.bit_depth // 8)
        if lines.sequence != h.sequence or env.request_id != rid:
            raise ConnectionError(f"frame_lines for frame {lines.sequence} inside frame {h.sequence}")
        if lines.first_row != next_row or lines.rows == 0 or lines.first_row + lines.rows > h.height:
            raise ConnectionError(f"frame {h.sequence}: block of rows {lines.first_row}..."
                                  f"{lines.first_row + lines.rows} where row {next_row} was due")
        if len(lines.payload) != lines.rows * row_bytes:
            raise ConnectionError(f"frame {h.sequence}: block of {lines.rows} rows has {len(lines.payload)} bytes")
        buf[next_row * row_bytes:(next_row + lines.rows) * row_bytes] = lines.payload
        self._assembly[3] = next_row + lines.rows
        if self._assembly[3] < h.height:
            return None
        self._assembly = None
        out = envelope_pb2.Envelope()
        out.request_id = rid
        out.frame.header.CopyFrom(h)
        out.frame.payload = bytes(buf)
        return out

    def _heartbeat_loop(self):
        while not self._closed.wait(1.0):
            hb = envelope_pb2.Envelope()
            hb.heartbeat.sent_ns = time.time_ns()
            try:
                self._send(hb)
            except OSError:
                return

    def _call(self, env, want, timeout=None):
        reply = _raise_if_status(self._request(env, timeout))
        if reply.WhichOneof("body") != want:
            raise SemservoError("PROTOCOL_ERROR", f"expected {want}, got {reply.WhichOneof('body')}")
        return getattr(reply, want)

    # -- the API ----------------------------------------------------------------------------
    def status(self):
        env = envelope_pb2.Envelope()
        env.status_request.SetInParent()
        return self._call(env, "server_status")

    def grab(self, wait_new=False, timeout_ms=10000):
        """The latest frame as (FrameHeader, payload bytes); with wait_new a fresh one, scanned
        after this call with every setting set_param() had acknowledged in force (a stale frame
        from the server raises FAILED_PRECONDITION instead of being returned)."""
        want_seq, want_gen = self._acked
        env = envelope_pb2.Envelope()
        env.grab.wait_new = wait_new
        env.grab.timeout_ms = timeout_ms
        f = self._call(env, "frame", timeout=timeout_ms / 1000 + 2)
        h = f.header
        if wait_new and (h.sequence < want_seq or h.settings_generation < want_gen):
            raise SemservoError("FAILED_PRECONDITION",
                                f"grab --new returned frame #{h.sequence} (settings generation "
                                f"{h.settings_generation}), scanned before the acknowledged settings took "
                                f"effect (from frame #{want_seq}, generation {want_gen})")
        return f.header, f.payload

    def get_param(self, name):
        env = envelope_pb2.Envelope()
        env.get_param.name = name
        return list(self._call(env, "get_param_reply").params)

    def set_param(self, name, value):
        env = envelope_pb2.Envelope()
        env.set_param.name = name
        env.set_param.value.CopyFrom(_value(float(value)))
        r = self._call(env, "set_param_reply")
        with self._pending_lock:
            self._acked = (max(self._acked[0], r.effective_from_sequence),
                           max(self._acked[1], r.settings_generation))
        return r

    def start(self, task, **params):
        env = envelope_pb2.Envelope()
        env.task_request.task = task
        for k, v in params.items():
            env.task_request.params[k].CopyFrom(_value(v))
        return self._call(env, "task_started")

    def wait(self, run_id, timeout=None, on_progress=None):
        """Blocks until the run ends; returns its TaskResult (calls on_progress per event)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._runs_cv:
                events = self._runs.pop(run_id, [])
                if not events:
                    if self._closed.is_set():
                        raise SemservoError("UNAVAILABLE", self.close_reason or "connection closed")
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        raise SemservoError("DEADLINE_EXCEEDED", f"run {run_id} did not finish within {timeout} s")
                    self._runs_cv.wait(timeout=0.5 if left is None else min(left, 0.5))
                    continue
            for i, e in enumerate(events):
                if e.WhichOneof("body") == "task_result":
                    rest = events[i + 1:]
                    if rest:
                        with self._runs_cv:
                            self._runs.setdefault(run_id, [])[:0] = rest
                    return e.task_result
                if on_progress:
                    on_progress(e.task_progress)

    def run(self, task, timeout=None, on_progress=None, **params):
        """Starts a task and waits for its result."""
        started = self.start(task, **params)
        return self.wait(started.run_id, timeout=timeout, on_progress=on_progress)

    def pick_and_place(self, timeout=None, on_progress=None, part_roi=None, **params):
        """Runs the pick-and-place task (docs/tasks-handling.md) with keyword parameters of the
        task (target_dx_um, target_dy_um, target_rotation_deg, part_roi, part_template,
        grip_force_un, max_force_un, approach_margin_um, lift_um, release_strategy, min_snr_db);
        a parameter given as None keeps the task's default, part_roi may be an (x, y, w, h)
        tuple. Waits for the end and returns a PickAndPlaceResult; a failed or cancelled run is
        returned too (ok False, phase and reason set), a refused start raises SemservoError."""
        if part_roi is not None:
            params["part_roi"] = part_roi if isinstance(part_roi, str) else ",".join(str(int(v)) for v in part_roi)
        params = {k: v for k, v in params.items() if v is not None}
        result = self.run("pick-and-place", timeout=timeout, on_progress=on_progress, **params)
        return PickAndPlaceResult(result, _placement(result), _force_trace(result))

    def cancel(self, run_id=""):
        env = envelope_pb2.Envelope()
        env.cancel_task.run_id = run_id
        _raise_if_status(self._request(env))

    def task_status(self, run_id=""):
        env = envelope_pb2.Envelope()
        env.task_status_request.run_id = run_id
        return list(self._call(env, "task_status_reply").runs)

    def device(self, device, action, values=(), unit="", relative=False):
        env = envelope_pb2.Envelope()
        env.device_command.device = device
        env.device_command.action = action
        env.device_command.values.extend(values)
        env.device_command.unit = unit
        env.device_command.relative = relative
        return self._call(env, "device_reply", timeout=30)


def state_name(state):
    return task_pb2.TaskState.Name(state).replace("TASK_STATE_", "").lower()
