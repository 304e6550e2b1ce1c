"""A service started by a supervisor (`wheelmesh up`, `demo`, the bench) stops when that
supervisor is gone, however it went: its services run in sessions of their own (so that a
terminal's Ctrl-C reaches the supervisor alone, which forwards it), so a SIGKILLed
supervisor would otherwise leave them running, the sim stepping for nobody.

The supervisor names itself to its children in SUPERVISOR_PID_ENV; a process started by
hand or by docker compose has no such variable and watches nothing."""

from __future__ import annotations

import logging
import os
import signal
import threading

SUPERVISOR_PID_ENV = "WHEELMESH_SUPERVISOR_PID"
POLL_S = 0.5  # how often the supervisor is looked for

log = logging.getLogger("wheelmesh.supervisor_watch")


def supervisor_alive(pid: int) -> bool:
    """Is `pid` a live process (a zombie its parent has yet to reap counts as gone)?"""
    if not os.path.isdir("/proc"):  # not Linux: whether it exists at all
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # someone else's: it exists
            pass
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            return stat.read().rsplit(b")", 1)[1].split()[0] != b"Z"
    except FileNotFoundError:
        return False


def stop_when_the_supervisor_goes(stop: threading.Event) -> None:
    """If a supervisor started us, SIGTERM ourselves once it is gone: the same way out as
    a signal from it (the handlers stop every loop and close the session)."""
    value = os.environ.get(SUPERVISOR_PID_ENV)
    if not value or not value.isdigit():
        return
    pid = int(value)

    def watch() -> None:
        while not stop.wait(POLL_S):
            if not supervisor_alive(pid):
                log.error("the supervisor that started this service (pid %d) is gone: stopping", pid)
                os.kill(os.getpid(), signal.SIGTERM)
                return

    threading.Thread(target=watch, name="supervisor-watch", daemon=True).start()
