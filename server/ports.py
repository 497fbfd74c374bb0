"""The two ports `scanguide serve` needs, checked before anything heavy is imported or started.

A light module of its own (socket and errno only), so that `scanguide serve` can name a taken
port within a fraction of a second: importing the server (viser, FastAPI, the compiled control
kernels) takes seconds.
"""

from __future__ import annotations

import errno
import socket

from app.errors import ScanguideError

VIEW = "3-D view"
API = "API"


class PortInUseError(ScanguideError):
    """A port `scanguide serve` needs is taken (by another server, or an earlier scanguide)."""

    def __init__(self, port: int, role: str, host: str) -> None:
        super().__init__(f"port {port} ({role}) is in use on {host}")
        self.port = port


def bind_port(host: str, port: int, role: str) -> socket.socket:
    """A TCP socket bound to (host, port), not yet listening.

    Like uvicorn and viser it sets SO_REUSEADDR: a closed connection in TIME_WAIT is no
    conflict, a listening socket is.

    Raises:
        PortInUseError: another socket holds the port.
    """
    family = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)[0][0]
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise PortInUseError(port, role, host) from None
        raise
    return sock


def check_free(host: str, port: int, role: str) -> None:
    """Raise PortInUseError now if (host, port) is taken; bind nothing (`serve` binds again)."""
    bind_port(host, port, role).close()
