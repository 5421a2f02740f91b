"""Execute one tool call on a tau2 environment, bounded in time, producing the tool message tau2 would record.

tau2's ``calculate`` tool ``eval``s its argument: ``9**9**9**9`` runs in C with the GIL held, so no thread,
signal or timer in this process can stop it. Such tools (``ISOLATED_TOOLS``) run in a forked child that is
killed after ``timeout_s``; they only compute a string, so no DB state has to come back from the child.
Every other tau2 tool is a lookup or update on the in-memory DB whose work is bounded by the DB and argument
sizes, so it runs in-process (a fork per call would cost milliseconds, a worker process per env an IPC round
trip per call). An exception that escapes tau2's own handling becomes an error tool message too.
This module does not validate arguments or decide what counts as invalid (see ``envs.tau2_env``).
"""

from __future__ import annotations

import json
import os
import select
import signal
import time

from tau2.data_model.message import ToolCall, ToolMessage
from tau2.environment.environment import Environment

ISOLATED_TOOLS = frozenset({"calculate"})


def run_tool_call(environment: Environment, call: ToolCall, timeout_s: float) -> tuple[ToolMessage, str]:
    """Return ``(tool message, status)``, status being ``"ok"``, ``"timeout"`` or ``"exception"``."""
    if call.name in ISOLATED_TOOLS and hasattr(os, "fork"):
        return _run_forked(environment, call, timeout_s)
    try:
        return environment.get_response(call), "ok"
    except Exception as exc:  # tau2 catches tool errors, but not e.g. an unserializable tool result
        return _error(call, f"Error: {type(exc).__name__}: {exc}"), "exception"


def _run_forked(environment: Environment, call: ToolCall, timeout_s: float) -> tuple[ToolMessage, str]:
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: compute tau2's tool message, send it, exit without running any cleanup
        status = 1
        try:
            os.close(read_fd)
            message = environment.get_response(call)
            _write_all(write_fd, json.dumps({"content": message.content, "error": message.error}).encode())
            status = 0
        finally:
            os._exit(status)
    os.close(write_fd)
    try:
        payload = _read_until(read_fd, deadline=time.monotonic() + timeout_s)
    finally:
        os.close(read_fd)
        _reap(pid)
    if payload is None:
        return _error(call, f"Error: tool '{call.name}' did not return within {timeout_s:g} s and was stopped."), "timeout"
    try:
        result = json.loads(payload)
    except json.JSONDecodeError:
        return _error(call, f"Error: tool '{call.name}' failed unexpectedly."), "exception"
    return ToolMessage(id=call.id, role="tool", content=result["content"], requestor=call.requestor, error=result["error"]), "ok"


def _read_until(fd: int, deadline: float) -> bytes | None:
    """Read until EOF; ``None`` if the deadline passes first."""
    chunks = []
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or not select.select([fd], [], [], remaining)[0]:
            return None
        chunk = os.read(fd, 1 << 16)
        if not chunk:
            return b"".join(chunks)
        chunks.append(chunk)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _reap(pid: int) -> None:
    """Kill the child (a no-op if it already exited, as it is a zombie until waited for) and wait for it."""
    try:
        os.kill(pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    os.waitpid(pid, 0)


def _error(call: ToolCall, content: str) -> ToolMessage:
    return ToolMessage(id=call.id, role="tool", content=content, requestor=call.requestor, error=True)
