"""What the ``paracoord`` subcommands share: exit codes, argument types, error output."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from runtime.arg_types import (  # noqa: F401  (re-exported: the CLI's argument types)
    MAX_AGENTS,
    MAX_SECONDS,
    agent_count,
    int_within,
    key_name,
    positive_float,
    positive_seconds,
)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
#: Exit code when the reader of stdout went away (a shell shows 128 + SIGPIPE for it).
EXIT_BROKEN_PIPE = 141


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return int_within(text, 1, math.inf, "a positive integer")


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return int_within(text, 0, math.inf, "an integer >= 0")


def port_number(text: str) -> int:
    """argparse type: a TCP port, 1 to 65535."""
    return int_within(text, 1, 65535, "a port number (1-65535)")


def int_list(text: str) -> list[int]:
    """argparse type: positive integers separated by commas (``10,50,200``)."""
    try:
        values = [int(v) for v in text.split(",")]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas: {text}") from err
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected positive integers: {text}")
    return values


def method_list(text: str, choices: Sequence[str], flag: str) -> tuple[str, ...]:
    """The comma-separated method names of ``flag`` (``--methods``, ``--solve``).

    Parameters
    ----------
    text : str
        The flag's value; empty items between commas are ignored.
    choices : sequence of str
        The methods the command knows.
    flag : str
        The flag, for the message.

    Returns
    -------
    tuple of str
        At least one name, each one of ``choices``.

    Raises
    ------
    ValueError
        No name at all (an empty list would run nothing, or only a default), or an
        unknown one.
    """
    methods = tuple(m for m in text.split(",") if m)
    known = ", ".join(choices)
    if not methods:
        raise ValueError(f"{flag} names no method; choose from {known}")
    unknown = [m for m in methods if m not in choices]
    if unknown:
        raise ValueError(f"{flag}: unknown method(s) {', '.join(unknown)}; choose from {known}")
    return methods


def writable_directory(text: str) -> str:
    """argparse type: a directory for figures or logs, made (with its parents) if missing
    and checked writable before the run whose files it receives starts."""
    path = Path(text)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise argparse.ArgumentTypeError(
            f"cannot make the directory {text!r}: {err.strerror or err}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"the directory {text!r} is not writable")
    return text


def output_file(text: str) -> str:
    """argparse type: a file to write, in a directory that exists and is writable (checked
    before the run whose results it receives starts)."""
    path = Path(text)
    parent = path.parent if str(path.parent) else Path(".")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, expected a file name")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"no such directory: {str(parent)!r}")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists()
                                                     and not os.access(path, os.W_OK)):
        raise argparse.ArgumentTypeError(f"cannot write {text!r}")
    return text


def node_at_time(text: str) -> tuple[str, float]:
    """argparse type: ``NAME@SECONDS``, a node's name and a finite time of at least 0."""
    name, sep, at = text.partition("@")
    try:
        seconds = float(at)
    except ValueError:
        seconds = math.nan
    if not sep or not name or not (math.isfinite(seconds) and seconds >= 0):
        raise argparse.ArgumentTypeError(
            f"expected NAME@SECONDS with a time of at least 0, got {text!r}")
    return name, seconds


def report_error(args: argparse.Namespace, message: str, code: int,
                 prog: str = "paracoord") -> int:
    """Print one error line (or a JSON object with ``--json``); return ``code``."""
    if getattr(args, "json", False):
        print(json.dumps({"status": "error", "message": message}))
    else:
        print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def guarded(fn: Callable[[argparse.Namespace], int], prog: str = "paracoord"
            ) -> Callable[[argparse.Namespace], int]:
    """``fn`` with bad input (``ValueError``) as one line and exit code 2, and any other
    failure as one line and exit code 1 (a traceback with ``PARACOORD_DEBUG=1``)."""

    def run(args: argparse.Namespace) -> int:
        try:
            return fn(args)
        except ValueError as exc:  # usage errors and the numerics' field errors
            return report_error(args, str(exc), EXIT_USAGE, prog)
        except BrokenPipeError:
            raise  # the reader of stdout left: paracoord.cli.main ends quietly
        except Exception as exc:
            if os.environ.get("PARACOORD_DEBUG"):
                raise
            return report_error(args, f"internal error: {type(exc).__name__}: {exc}",
                                EXIT_FAILED, prog)

    return run


def print_usage(parser: argparse.ArgumentParser) -> int:
    """Help of ``parser`` on stderr; the usage exit code."""
    parser.print_help(sys.stderr)
    return EXIT_USAGE


def check_bus_speed(speed: float, duration: float, option: str,
                    fastest: float) -> None:
    """Refuse a ``--speed`` the processes cannot keep up with, or one whose run would last
    longer than :data:`MAX_SECONDS` (a week) of wall time.

    Parameters
    ----------
    speed : float
        Simulated seconds per wall second.
    duration : float
        Simulated seconds of the run.
    option : str
        The option that set ``duration``, for the message.
    fastest : float
        The largest speed that was measured to work.

    Raises
    ------
    ValueError
        One line naming ``--speed`` (exit 2 under :func:`guarded`).
    """
    if speed > fastest:
        raise ValueError(f"--speed: at most {fastest:g} (faster, the node processes fall "
                         "behind and the bus run no longer matches its lock-step replay), got "
                         f"{speed:g}")
    wall = duration / speed
    if wall > MAX_SECONDS:
        raise ValueError(f"--speed: x{speed:g} makes the {duration:g} s run ({option}) last "
                         f"{wall:.3g} s of wall time, more than a week ({MAX_SECONDS:g} s); "
                         f"give at least {duration / MAX_SECONDS:.3g}")
