"""The process runtime every paracoord process uses (agents, coordinator, router, nodes).

One role: the life of an OS process around its bus work.

* **Signals**: SIGINT, SIGTERM and SIGHUP set :attr:`ProcessRuntime.stop`; the main
  thread waits in :meth:`ProcessRuntime.wait` and then shuts down.
* **Parent watchdog**: with ``--parent-pid`` the process exits by itself when the
  launching process is gone, so a launcher killed with SIGKILL leaves no orphans.
* **Readiness**: :func:`announce_ready` prints one line that launchers and tests wait
  for (``paracoord <role>: serving ...``), after every declaration is made.
* **Shutdown**: :meth:`ProcessRuntime.exit_deadline` hard-exits a process whose clean
  shutdown hangs (closing a Zenoh session over a dead link can block).
* **Logging** on stderr, and the flags shared by every process.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable

from protocol.codec import CodecLimits
from runtime.arg_types import message_megabytes

__all__ = [
    "DEFAULT_ENDPOINT",
    "ProcessRuntime",
    "add_limit_arguments",
    "add_runtime_arguments",
    "announce_ready",
    "limits_from_args",
    "setup_logging",
]

#: Where clients connect when no ``--connect`` / ``--config`` is given.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ProcessRuntime:
    """Signals, parent watchdog and the main wait loop of a paracoord process.

    Parameters
    ----------
    parent_pid : int or None
        Exit when this process is gone (``None``: no watchdog).
    """

    def __init__(self, parent_pid: int | None = None) -> None:
        self.stop = threading.Event()
        self.parent_pid = parent_pid
        self.reason = ""

    def install(self) -> ProcessRuntime:
        """Install SIGINT/SIGTERM/SIGHUP handlers that set :attr:`stop` (main thread only)."""

        def handler(signum: int, _frame: object) -> None:
            self.reason = signal.Signals(signum).name
            self.stop.set()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
        if hasattr(signal, "SIGHUP"):
            signal.signal(signal.SIGHUP, handler)
        return self

    def parent_alive(self) -> bool:
        """Whether the watched parent process still exists (always true without one)."""
        if self.parent_pid is None:
            return True
        if os.getppid() != self.parent_pid:
            return False
        try:
            os.kill(self.parent_pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def exit_deadline(self, seconds: float = 3.0, code: int = 0) -> None:
        """Hard-exit the process if shutting down takes longer than ``seconds``."""

        def expire() -> None:
            time.sleep(seconds)
            sys.stderr.write(f"shutdown took longer than {seconds:g} s; exiting\n")
            sys.stderr.flush()
            os._exit(code)

        threading.Thread(target=expire, name="exit-deadline", daemon=True).start()

    def wait(self, tick: Callable[[], None] | None = None, period_s: float = 0.25) -> str:
        """Block until stopped (signal, parent gone, or :attr:`stop` set); the reason."""
        while not self.stop.wait(period_s):
            if not self.parent_alive():
                self.reason = f"parent process {self.parent_pid} is gone"
                break
            if tick is not None:
                tick()
        return self.reason or "stopped"


def announce_ready(role: str, what: str) -> None:
    """Print the readiness line ``paracoord <role>: <what>`` (flushed).

    Launchers and tests wait for this line; print it only once everything the
    process offers is declared on the bus.
    """
    print(f"paracoord {role}: {what}", flush=True)


def add_runtime_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags every paracoord process takes (logging, parent watchdog)."""
    parser.add_argument("--log-level", default="WARNING",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
                        help="Log level on stderr (default WARNING).")
    parser.add_argument("--parent-pid", type=int, default=None, help=argparse.SUPPRESS)


def add_limit_arguments(parser: argparse.ArgumentParser) -> None:
    """``--max-message-mb``: size limit of decoded messages and arrays."""
    parser.add_argument("--max-message-mb", type=message_megabytes, default=None, metavar="MB",
                        help="Largest message (and array) accepted, in MiB (default 64 for "
                        "a message, 32 for one array).")


def limits_from_args(args: argparse.Namespace) -> CodecLimits | None:
    """:class:`protocol.codec.CodecLimits` from ``--max-message-mb`` (``None``: defaults).

    Raises
    ------
    ValueError
        If the limit is not positive.
    """
    mb = getattr(args, "max_message_mb", None)
    if mb is None:
        return None
    if mb <= 0:
        raise ValueError("--max-message-mb must be positive")
    size = int(mb * 1024 * 1024)
    return CodecLimits(max_message_bytes=size, max_array_bytes=size)


def setup_logging(level: str) -> None:
    """Log to stderr at ``level`` with process id and logger name."""
    logging.basicConfig(level=getattr(logging, level, logging.WARNING), stream=sys.stderr,
                        format="%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s")
