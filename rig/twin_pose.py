"""The digital twin's pose source: the simulated platform pose served over TCP on 127.0.0.1, one line per sample.

Wire format (ASCII, one line per sample, pushed by the server to every connected client)::

    POSE <seq> <t_capture> <x> <y> <z> <alpha> <beta> <gamma>\\n

seq counts samples from 0; t_capture is ``time.monotonic()`` of the twin when the pose was sampled (the Linux
monotonic clock is one clock for all processes of a machine, so the driver can compare it with its own); the pose
is the platform frame in the world frame, m and rad. The server sends each sample ``latency`` s after its capture
(a sensor's delay). :class:`TwinPoseSource` is the driver's side, a :class:`rig.pose.PoseSource`.
"""

from __future__ import annotations

import heapq
import select
import socket
import threading
import time

import numpy as np

from rig.errors import DeviceError
from rig.pose import PoseSample

PREFIX = "POSE"
MAX_LINE = 512


def encode_sample(seq: int, sample: PoseSample) -> bytes:
    values = " ".join(repr(float(v)) for v in sample.pose)
    return f"{PREFIX} {seq} {sample.t_capture!r} {values}\n".encode()


def decode_sample(line: bytes) -> tuple[int, PoseSample] | None:
    """(seq, sample) of one line, or None if it is not a well-formed finite sample (never raises)."""
    try:
        parts = line.decode("ascii").split()
    except UnicodeDecodeError:
        return None
    if len(parts) != 9 or parts[0] != PREFIX:
        return None
    try:
        seq, numbers = int(parts[1]), np.array([float(p) for p in parts[2:]])
    except ValueError:
        return None
    if seq < 0 or not np.all(np.isfinite(numbers)):
        return None
    return seq, PoseSample(pose=numbers[1:], t_capture=float(numbers[0]))


class PoseServer:
    """Serves pose samples to any number of clients on ``url`` (tcp://127.0.0.1:PORT); ``port`` 0: any free one."""

    def __init__(self, port: int = 0, latency: float = 0.0):
        self.latency = latency
        self.paused = False  # a lost pose (fault injection): samples are dropped while set
        self._listener = socket.create_server(("127.0.0.1", port))
        self.url = f"tcp://127.0.0.1:{self._listener.getsockname()[1]}"
        self._clients: list[socket.socket] = []
        self._queue: list[tuple[float, int, bytes]] = []
        self._seq = 0
        self._wake = threading.Condition()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, name="pose server accept", daemon=True),
                         threading.Thread(target=self._send, name="pose server send", daemon=True)]
        for t in self._threads:
            t.start()

    def publish(self, sample: PoseSample) -> None:
        """Queue a sample; it goes out ``latency`` s after its capture time."""
        if self.paused:
            return
        with self._wake:
            heapq.heappush(self._queue, (sample.t_capture + self.latency, self._seq, encode_sample(self._seq, sample)))
            self._seq += 1
            self._wake.notify()

    def _accept(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._listener], [], [], 0.05)
            if ready and not self._stop.is_set():
                conn, _ = self._listener.accept()
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                with self._wake:
                    self._clients.append(conn)

    def _send(self) -> None:
        with self._wake:
            while not self._stop.is_set():
                if not self._queue:
                    self._wake.wait(0.05)
                    continue
                due = self._queue[0][0] - time.monotonic()
                if due > 0:
                    self._wake.wait(due)
                    continue
                _, _, data = heapq.heappop(self._queue)
                for conn in list(self._clients):
                    try:
                        conn.sendall(data)
                    except OSError:
                        self._clients.remove(conn)
                        conn.close()

    def close(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        for t in self._threads:
            t.join(timeout=2.0)
        for conn in self._clients:
            conn.close()
        self._listener.close()


class TwinPoseSource:
    """:class:`rig.pose.PoseSource` reading a :class:`PoseServer` at ``url`` (tcp://127.0.0.1:PORT) in a thread."""

    def __init__(self, url: str | None, timeout: float = 1.0):
        self.url = url
        self.timeout = timeout
        self.received = 0
        self.malformed = 0
        self._latest: PoseSample | None = None
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def open(self) -> None:
        if not self.url:
            raise DeviceError("rig.pose_url is not set (the twin's pose server, tcp://127.0.0.1:PORT)")
        host, sep, port = self.url.removeprefix("tcp://").rpartition(":")
        if not self.url.startswith("tcp://") or not sep or not port.isdigit():
            raise DeviceError(f"rig.pose_url must look like tcp://127.0.0.1:PORT, got {self.url!r}")
        try:
            self._sock = socket.create_connection((host, int(port)), timeout=self.timeout)
        except OSError as e:
            raise DeviceError(f"cannot connect to the pose server at {self.url} ({e})") from e
        self._stop.clear()
        self._thread = threading.Thread(target=self._read, name=f"pose {self.url}", daemon=True)
        self._thread.start()

    def _read(self) -> None:
        buffer = b""
        sock = self._sock
        while not self._stop.is_set():
            ready, _, _ = select.select([sock], [], [], 0.05)
            if not ready:
                continue
            try:
                data = sock.recv(4096)
            except OSError:
                return
            if not data:  # the server went away: no new samples, the loop sees them go stale
                return
            buffer += data
            *lines, buffer = buffer.split(b"\n")
            buffer = buffer[-MAX_LINE:]
            for line in lines:
                parsed = decode_sample(line)
                if parsed is None:
                    self.malformed += 1
                    continue
                self.received += 1
                self._latest = parsed[1]

    def latest(self) -> PoseSample | None:
        return self._latest

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None
