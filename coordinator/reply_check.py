"""Checks of an agent's answer against the request it answers, before the coordinator uses it.

A reply that decodes is not yet an answer to *this* question: a stale cache, a
confused or forged peer could send a well-formed piece of another subproblem,
of other multipliers, or of the wrong size, and the coordinator would sum it.
:func:`check_answer` compares what came back with what was asked and raises
:class:`ReplyMismatchError` naming the offending field. Pure functions of arrays.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from agents.qp.interior_point import SchurBlock
from agents.qp.piece import DualPiece, DualPoint, DualTrace, PrimalReport

__all__ = ["ReplyMismatchError", "check_answer"]


class ReplyMismatchError(ValueError):
    """An answer that does not fit its request.

    Attributes
    ----------
    field : str
        The offending field.
    detail : str
        What is wrong with it.
    """

    def __init__(self, field: str, detail: str) -> None:
        super().__init__(f"{field}: {detail}")
        self.field = field
        self.detail = detail


def _shape(field: str, value: np.ndarray, shape: tuple[int, ...]) -> None:
    if np.shape(value) != shape:
        raise ReplyMismatchError(field, f"shape {np.shape(value)}, expected {shape}")


def _finite(field: str, value: Any) -> None:
    if not np.all(np.isfinite(np.asarray(value, dtype=float))):
        raise ReplyMismatchError(field, "not finite")


def _same(field: str, got: np.ndarray, sent: np.ndarray) -> None:
    got = np.asarray(got)
    sent = np.asarray(sent)
    if got.shape != sent.shape or not np.array_equal(got, sent):
        raise ReplyMismatchError(field, "differs from the request's")


def check_answer(name: str, rows: np.ndarray, n_vars: int | None, method: str,
                 request: Mapping[str, Any], answer: Any) -> None:
    """Raise :class:`ReplyMismatchError` unless ``answer`` fits the request it answers.

    Parameters
    ----------
    name : str
        Subproblem the request was for.
    rows : (t,) int ndarray
        Its coupling rows (as assigned).
    n_vars : int or None
        Its number of variables (``None``: not checked).
    method : str
        The requested method.
    request : mapping
        The request's fields (``lam``, ``direction``, ``t_end``, ...).
    answer : object
        The decoded answer (:class:`DualPiece`, :class:`DualTrace`, ...).
    """
    t = int(np.size(rows))
    if isinstance(answer, DualPiece | DualTrace | DualPoint | PrimalReport | SchurBlock) \
            and answer.agent != name:
        raise ReplyMismatchError("agent", f"answer for {answer.agent!r}, asked {name!r}")
    if isinstance(answer, DualPiece | DualTrace | DualPoint | SchurBlock):
        _same("rows", answer.rows, rows)
    if method == "piece":
        if not isinstance(answer, DualPiece):
            raise ReplyMismatchError("type", f"{type(answer).__name__} for a piece request")
        _same("lam", answer.lam, request["lam"])
        _shape("gradient", answer.gradient, (t,))
        _shape("Q", answer.Q, (t, t))
        for field in ("value", "gradient", "Q"):
            _finite(field, getattr(answer, field))
        if t and not np.allclose(answer.Q, answer.Q.T, rtol=1e-8,
                                 atol=1e-10 * (1.0 + float(np.max(np.abs(answer.Q))))):
            raise ReplyMismatchError("Q", "not symmetric")
    elif method == "trace":
        if not isinstance(answer, DualTrace):
            raise ReplyMismatchError("type", f"{type(answer).__name__} for a trace request")
        m = int(np.size(answer.t))
        if m < 1:
            raise ReplyMismatchError("t", "no segment")
        _shape("coupling", answer.coupling, (m, t))
        _shape("rate", answer.rate, (m, t))
        _shape("value", answer.value, (m,))
        r = int(np.shape(answer.sign)[0]) if np.ndim(answer.sign) == 1 else -1
        _shape("V", answer.V, (t, r))
        _shape("segment", answer.segment, (r,))
        for field in ("t", "coupling", "rate", "value", "V", "sign", "t_reached"):
            _finite(field, getattr(answer, field))
        t_end = float(request["t_end"])
        ts = np.asarray(answer.t, dtype=float)
        # An extension continues the last ray where it stopped: it starts there.
        extend = bool(request.get("extend"))
        first = float(ts[0]) if extend and 0.0 <= ts[0] <= t_end else 0.0
        if ts[0] != first or np.any(np.diff(ts) < 0) or not first <= answer.t_reached <= t_end \
                or ts[-1] > answer.t_reached:
            raise ReplyMismatchError("t", f"segment starts do not lie in order in [0, {t_end:g}]")
        seg = np.asarray(answer.segment)
        low = 1 if extend else 0
        if r and (np.any(seg < low) or np.any(seg >= m)):
            raise ReplyMismatchError("segment", f"segment index outside [{low}, {m})")
    elif method in ("point", "augmented"):
        if not isinstance(answer, DualPoint):
            raise ReplyMismatchError("type", f"{type(answer).__name__} for a {method} request")
        _shape("gradient", answer.gradient, (t,))
        if n_vars is not None:
            _shape("x", answer.x, (n_vars,))
        for field in ("value", "gradient", "x"):
            _finite(field, getattr(answer, field))
    elif method == "primal":
        if not isinstance(answer, PrimalReport):
            raise ReplyMismatchError("type", f"{type(answer).__name__} for a primal request")
        _shape("coupling", answer.coupling, (t,))
        if n_vars is not None:
            _shape("x", answer.x, (n_vars,))
        for field in ("x", "objective", "coupling"):
            _finite(field, getattr(answer, field))
    elif method == "interior":
        if not isinstance(answer, SchurBlock):
            raise ReplyMismatchError("type", f"{type(answer).__name__} for an interior request")
        if request.get("direction") is None:
            _same("lam", answer.lam, request["lam"])
        _shape("hessian", answer.hessian, (t, t))
        for field in ("lam", "shift", "centring", "coupling"):
            _shape(field, getattr(answer, field), (t,))
        for field in ("lam", "hessian", "shift", "centring", "coupling", "gap", "residual",
                      "cost", "primal_step", "dual_step"):
            _finite(field, getattr(answer, field))
        if answer.gap < 0 or answer.pairs < 0 or not (0.0 <= answer.primal_step <= 1.0
                                                      and 0.0 <= answer.dual_step <= 1.0):
            raise ReplyMismatchError("gap", "negative gap or pairs, or a step outside [0, 1]")
        piece_at = request.get("piece_at")
        if (piece_at is None) != (answer.piece is None):
            raise ReplyMismatchError("piece", "a piece with an interior block not asked for, "
                                     "or none where it was")
        if piece_at is not None:
            check_answer(name, rows, n_vars, "piece", {"lam": piece_at}, answer.piece)
    elif method in ("support", "recenter", "ray") and (not isinstance(answer, float)
                                                or np.isnan(answer)):
        # support may be -inf (an unbounded direction); a NaN is never an answer
        raise ReplyMismatchError("value", f"{answer!r} is not a number")
