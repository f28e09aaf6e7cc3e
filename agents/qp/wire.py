"""Wire forms of the local agent's results: pieces, points and primal reports.

The agent owns these types (:mod:`agents.qp.piece`), so their conversions to and
from the models of :mod:`protocol.messages` live here, not in the wire layer.
Round trips are exact: arrays travel as raw little-endian bytes, so a piece
decoded by the coordinator is bit-for-bit the piece the agent computed.
"""

from __future__ import annotations

import dataclasses

from agents.qp.interior_point import SchurBlock
from agents.qp.piece import DualPiece, DualPoint, DualTrace, PrimalReport
from protocol.messages import PieceMsg, PointMsg, PrimalMsg, SchurBlockMsg, TraceMsg

__all__ = [
    "block_from_msg",
    "block_to_msg",
    "piece_from_msg",
    "piece_to_msg",
    "point_from_msg",
    "point_to_msg",
    "primal_from_msg",
    "primal_to_msg",
    "trace_from_msg",
    "trace_to_msg",
]


_PIECE_FIELDS = {f.name for f in dataclasses.fields(DualPiece)}


def piece_to_msg(piece: DualPiece) -> PieceMsg:
    """Wire form of a dual piece."""
    return PieceMsg(**{name: getattr(piece, name) for name in PieceMsg.model_fields})


def piece_from_msg(msg: PieceMsg) -> DualPiece:
    """Dual piece from its wire form."""
    values = {name: getattr(msg, name) for name in PieceMsg.model_fields
              if name in _PIECE_FIELDS}
    values["value"] = float(values["value"])
    values["changes"] = int(values["changes"])
    values["regularized"] = bool(values.get("regularized", False))
    return DualPiece(**values)


def trace_to_msg(trace: DualTrace) -> TraceMsg:
    """Wire form of a dual trace."""
    return TraceMsg(**{name: getattr(trace, name) for name in TraceMsg.model_fields})


def trace_from_msg(msg: TraceMsg) -> DualTrace:
    """Dual trace from its wire form."""
    values = {name: getattr(msg, name) for name in TraceMsg.model_fields}
    values["t_reached"] = float(values["t_reached"])
    return DualTrace(**values)


def point_to_msg(point: DualPoint) -> PointMsg:
    """Wire form of a dual point."""
    return PointMsg(**{name: getattr(point, name) for name in PointMsg.model_fields})


def point_from_msg(msg: PointMsg) -> DualPoint:
    """Dual point from its wire form."""
    return DualPoint(**{name: getattr(msg, name) for name in PointMsg.model_fields})


def primal_to_msg(report: PrimalReport) -> PrimalMsg:
    """Wire form of a primal report."""
    return PrimalMsg(**{name: getattr(report, name) for name in PrimalMsg.model_fields})


def primal_from_msg(msg: PrimalMsg) -> PrimalReport:
    """Primal report from its wire form."""
    return PrimalReport(**{name: getattr(msg, name) for name in PrimalMsg.model_fields})


def block_to_msg(block: SchurBlock) -> SchurBlockMsg:
    """Wire form of an interior-point block."""
    values = {name: getattr(block, name) for name in SchurBlockMsg.model_fields}
    values["piece"] = None if block.piece is None else piece_to_msg(block.piece)
    return SchurBlockMsg(**values)


def block_from_msg(msg: SchurBlockMsg) -> SchurBlock:
    """Interior-point block from its wire form."""
    values = {name: getattr(msg, name) for name in SchurBlockMsg.model_fields}
    for name in ("gap", "residual", "cost", "primal_step", "dual_step"):
        values[name] = float(values[name])
    values["pairs"] = int(values["pairs"])
    values["piece"] = None if msg.piece is None else piece_from_msg(msg.piece)
    return SchurBlock(**values)
