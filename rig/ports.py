"""Serve a byte-stream device emulator on a pseudo-terminal or a ``socket://`` TCP port, in a thread.

The emulator is a function ``handler(received: bytes) -> reply bytes`` (it keeps its own partial-frame buffer and
may sleep to emulate latency). Production code opens the served port unchanged: a pty by the slave's path, TCP by
``socket://127.0.0.1:PORT``.
"""

from __future__ import annotations

import os
import select
import socket
import threading
import tty
from collections.abc import Callable
from typing import Literal

Transport = Literal["pty", "tcp"]

POLL_INTERVAL = 0.02
"""How often the serving thread checks whether it should stop, s."""


class ServedPort:
    """A running emulator port. ``url`` is what a client opens; :meth:`close` stops the thread and frees the port.

    tcp_port: the TCP port to listen on (0: any free one); ignored for a pty.
    """

    def __init__(
        self, handler: Callable[[bytes], bytes], transport: Transport = "tcp", name: str = "emulator", tcp_port: int = 0
    ) -> None:
        self._handler = handler
        self._stop = threading.Event()
        self.transport = transport
        if transport == "pty":
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)  # no echo, no newline translation: bytes pass unchanged
            self.url = os.ttyname(self._slave)
            target = self._serve_pty
        elif transport == "tcp":
            self._listener = socket.create_server(("127.0.0.1", tcp_port))
            self.url = f"socket://127.0.0.1:{self._listener.getsockname()[1]}"
            target = self._serve_tcp
        else:
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        self._thread = threading.Thread(target=target, name=f"{name} {self.url}", daemon=True)
        self._thread.start()

    def _serve_pty(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], POLL_INTERVAL)
            if not ready:
                continue
            try:
                data = os.read(self._master, 4096)
            except OSError:  # no client has the slave open (EIO): wait for one
                self._stop.wait(POLL_INTERVAL)
                continue
            reply = self._handler(data)
            if reply:
                os.write(self._master, reply)

    def _serve_tcp(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self._listener], [], [], POLL_INTERVAL)
            if not ready:
                continue
            connection, _ = self._listener.accept()
            with connection:
                connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                while not self._stop.is_set():
                    ready, _, _ = select.select([connection], [], [], POLL_INTERVAL)
                    if not ready:
                        continue
                    try:
                        data = connection.recv(4096)
                    except OSError:
                        break
                    if not data:  # the client closed: accept the next one
                        break
                    reply = self._handler(data)
                    if reply:
                        try:
                            connection.sendall(reply)
                        except OSError:
                            break

    def close(self) -> None:
        """Stop serving and release the port; safe to call twice."""
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.transport == "pty":
            os.close(self._master)
            os.close(self._slave)
        else:
            self._listener.close()
