"""argparse types that every process shares (the ``paracoord`` CLI and the processes it
starts): bounded integers and seconds, names that are Zenoh key chunks.

They raise :class:`argparse.ArgumentTypeError`, so argparse reports a bad value as a
usage error (exit 2) naming the flag.
"""

from __future__ import annotations

import argparse
import math


def int_within(text: str, low: int, high: float, what: str) -> int:
    """``text`` as an integer in ``[low, high]``, else an argparse error ``expected WHAT``.

    Parameters
    ----------
    text : str
        The flag's value.
    low, high : int, float
        The bounds (``high`` may be ``math.inf``).
    what : str
        What the flag takes, for the message (``"a port number (1-65535)"``).

    Returns
    -------
    int
    """
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}") from err
    if not low <= value <= high:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value


def _finite_float(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}") from err
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (a time, a speed, a tolerance)."""
    value = _finite_float(text, "a positive number")
    if value <= 0.0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


#: Longest deadline or time budget :func:`positive_seconds` accepts: one week. Longer is a
#: typo, and far longer values overflow the OS timers (``OverflowError`` from ``select``,
#: ``threading`` and ``subprocess`` deadlines) instead of being refused.
MAX_SECONDS = 7 * 24 * 3600.0


def positive_seconds(text: str) -> float:
    """argparse type: a deadline or time budget, a number of seconds > 0 and at most
    :data:`MAX_SECONDS` (one week).

    Parameters
    ----------
    text : str
        The flag's value, e.g. ``"20"`` or ``"0.5"``.

    Returns
    -------
    float
        The number of seconds.
    """
    what = f"a number of seconds > 0 and at most {MAX_SECONDS:g}"
    value = _finite_float(text, what)
    if not 0.0 < value <= MAX_SECONDS:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value


#: Most agent ids a deployment may be asked to wait for.
MAX_AGENTS = 100_000


def agent_count(text: str) -> int:
    """argparse type: a number of agents, 1 to :data:`MAX_AGENTS`."""
    return int_within(text, 1, MAX_AGENTS, f"a number of agents (1-{MAX_AGENTS})")


def key_name(text: str) -> str:
    """argparse type: a deployment, coordinator or agent name, one chunk of a Zenoh key
    (letters, digits, ``_``, ``.`` and ``-``)."""
    from protocol.keys import KeyExprError, check_name

    try:
        return check_name(text)
    except KeyExprError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


#: Largest ``--max-message-mb``: a message or an array of 4 GiB.
MAX_MESSAGE_MB = 4096.0


def message_megabytes(text: str) -> float:
    """argparse type: a message size limit in MiB, > 0 and at most :data:`MAX_MESSAGE_MB`."""
    what = f"a size in MiB > 0 and at most {MAX_MESSAGE_MB:g}"
    value = _finite_float(text, what)
    if not 0.0 < value <= MAX_MESSAGE_MB:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text}")
    return value
