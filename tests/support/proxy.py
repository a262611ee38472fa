"""A link that can be cut: a loopback TCP proxy between two Zenoh peers, and a listener that gossips to no one."""

from __future__ import annotations

import json
import socket
import threading

import zenoh

from estimator.wire import zenoh_io as zio
from tests.support.daemon import NO_SCOUTING


class TcpProxy:
    """A loopback TCP forwarder to ``target_port``; ``cut()`` resets every link through it at once.

    Put it between two Zenoh peers (one connects to ``endpoint``, the other
    listens on the target) to cut their link without closing either session;
    the connecting peer then reconnects through the proxy by itself.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self._lock = threading.Lock()
        self._socks: list[socket.socket] = []
        self._closed = False
        self.accepted = 0
        self.refusing = threading.Event()
        threading.Thread(target=self._accept, daemon=True, name="test-proxy").start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            if self.refusing.is_set():
                _reset(conn)
                continue
            try:
                up = socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
            except OSError:
                _reset(conn)
                continue
            with self._lock:
                if self._closed:
                    _reset(conn)
                    _reset(up)
                    return
                self._socks += [conn, up]
                self.accepted += 1
            for a, b in ((conn, up), (up, conn)):
                threading.Thread(target=_pump, args=(a, b), daemon=True, name="test-proxy-pump").start()

    def cut(self) -> None:
        """Reset every open link (RST: both ends see the connection die)."""
        with self._lock:
            socks, self._socks = self._socks, []
        for s in socks:
            _reset(s)

    def close(self) -> None:
        with self._lock:
            self._closed = True
        try:
            self._server.close()
        except OSError:
            pass
        self.cut()


def _reset(s: socket.socket) -> None:
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
    except OSError:
        pass
    try:
        s.close()
    except OSError:
        pass


def _pump(src: socket.socket, dst: socket.socket) -> None:
    try:
        while True:
            data = src.recv(65536)
            if not data:
                break
            dst.sendall(data)
    except OSError:
        pass
    for s in (src, dst):
        try:
            s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass


def open_listener(endpoint: str, gossip: bool = False) -> zenoh.Session:
    """A Zenoh peer listening on ``endpoint``, no scouting, gossip off (the proxy stays the only path)."""
    conf = zio.zenoh_config(NO_SCOUTING, listen=[endpoint])
    conf.insert_json5("scouting/gossip/enabled", json.dumps(gossip))
    return zenoh.open(conf)
