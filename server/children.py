"""Child processes of the server (training stations, replays): spawned, handshaken, stopped.

A child gets one end of a pipe and answers ``("ready", payload)`` once it serves, or
``("error", message)``; `spawn_child` waits for that. `stop_child` asks it to stop through the
pipe and kills it if it does not exit in time.
"""

from __future__ import annotations

import contextlib
import multiprocessing
from collections.abc import Callable, Mapping
from multiprocessing.connection import Connection
from multiprocessing.process import BaseProcess
from typing import Any

from app.errors import ScanguideError

#: spawn: a fresh interpreter, not a fork of this multi-threaded server.
CONTEXT = multiprocessing.get_context("spawn")


def spawn_child(
    target: Callable[..., None],
    args: tuple[Any, ...],
    *,
    kwargs: Mapping[str, Any] | None = None,
    name: str,
    daemon: bool,
    timeout: float,
    error: type[ScanguideError],
    what: str,
) -> tuple[BaseProcess, Connection, Any]:
    """Start ``target(conn, *args, **kwargs)`` in a new process and wait until it is ready.

    Args:
        daemon: Killed with this process (a daemonic child may not have children itself).
        timeout: How long it has to come up [s].
        error: Raised, naming ``what``, when it fails to start or says why it cannot.

    Returns:
        The process, this side's pipe end and the child's ready payload.
    """
    parent, child = CONTEXT.Pipe()
    process = CONTEXT.Process(
        target=target, args=(child, *args), kwargs=dict(kwargs or {}), name=name, daemon=daemon
    )
    process.start()
    child.close()
    try:
        if not parent.poll(timeout):
            process.kill()
            raise error(f"{what} did not start in {timeout:g} s")
        kind, payload = parent.recv()
    except (EOFError, OSError):
        process.join(5.0)
        kind, payload = "error", f"its process exited with code {process.exitcode}"
    except BaseException:
        parent.close()
        raise
    if kind != "ready":
        process.join(5.0)
        parent.close()
        raise error(f"{what} failed: {payload}")
    return process, parent, payload


def stop_child(
    process: BaseProcess, conn: Connection, request: object, timeout: float = 10.0
) -> None:
    """Send ``request`` (its stop word; skipped if None), wait ``timeout`` s, then kill."""
    if request is not None:
        with contextlib.suppress(OSError):
            conn.send(request)
    process.join(timeout)
    if process.is_alive():
        process.kill()
        process.join(5.0)
    conn.close()
