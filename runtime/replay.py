"""Replay a wall-time run's timing faults in lock-step.

A node host of a wall-time run lists, in its heartbeat, every way in which the
node's inputs differed from what a lock-step run of the same nodes would have
shown it (:class:`~protocol.status.TimingFault`): samples that came late (seen
from a later release), samples lost, releases missed. A :class:`TimingReplay`
built from that list makes a lock-step host do the same: hold a late sample
back until the release that saw it, drop lost or never-seen samples, skip the
missed releases. The lock-step run with every node's replay then sees, release
by release, what the wall-time run saw, so (the nodes being deterministic) it
produces the same samples bit for bit, up to the first fault that cannot be
replayed (a sample read ahead of its time, a record that overflowed).

Times are matched within :attr:`TimingReplay.tolerance_s`: the wall-time
record is converted to lock-step time by :meth:`TimingReplay.from_record`
(``(t - t0) / scale``), which leaves rounding of the Unix times behind (1e-5 s
of wall time, so ``1e-5 / scale`` in lock-step time).

A heartbeat lists only the newest faults (:data:`protocol.status.TIMING_RECORD_WINDOW`);
:class:`TimingRecords` merges the windows of the heartbeats an observer received
into each node's whole record and says whether it has every fault. A node that
reads its inputs' staleness flags (``Inputs.is_stale``) is replayed exactly only
while they agree: they come from the staleness watch, which is not replayed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from protocol.status import Heartbeat, TimingFault

__all__ = ["TimingRecords", "TimingReplay"]


@dataclass
class TimingReplay:
    """What one node saw differently from lock-step, in lock-step time.

    Attributes
    ----------
    faults : list of TimingFault
        The node's recorded faults, times already in lock-step units.
    exact_until : float or None
        Release time from which the replay is no longer exact (``None``: all of it).
    tolerance_s : float
        Two times closer than this are the same instant.
    """

    faults: list[TimingFault] = field(default_factory=list)
    exact_until: float | None = None
    tolerance_s: float = 1e-5

    @classmethod
    def from_record(cls, record: Sequence[TimingFault], t0: float = 0.0, scale: float = 1.0,
                    complete: bool = True, first_fault_t: float | None = None
                    ) -> TimingReplay:
        """A replay from a heartbeat's ``timing_record``, in lock-step time.

        Parameters
        ----------
        record : sequence of TimingFault
            The faults, in the wall-time run's release-time units.
        t0, scale : float
            Lock-step time is ``(t - t0) / scale``.
        complete : bool
            Whether the record holds every fault of the node; if not, the replay is
            exact only before ``first_fault_t``.
        first_fault_t : float, optional
            The heartbeat's ``first_timing_fault_t`` (wall-time units).
        """
        def conv(t: float | None) -> float | None:
            return None if t is None else (t - t0) / scale

        faults = [f.model_copy(update={"release_t": conv(f.release_t), "t": conv(f.t),
                                       "until_t": conv(f.until_t)}) for f in record]
        ends = [f.release_t for f in faults if f.kind == "read_ahead"]
        if not complete and first_fault_t is not None:
            ends.append(conv(first_fault_t))
        # Unix stamps carry a few 1e-7 s of rounding, 1 / scale times more in lock-step time.
        return cls(faults, min(ends) if ends else None, tolerance_s=1e-5 / scale)

    def intercept(self, port: str, source: str, t: float) -> tuple[bool, float | None]:
        """What to do with a sample stamped ``t`` from ``source`` on ``port``.

        Returns
        -------
        (bool, float or None)
            ``(False, None)``: deliver now; ``(True, None)``: drop it; ``(True, r)``:
            hold it back until the release at ``r``.
        """
        tol = self.tolerance_s
        for f in self.faults:
            if f.port != port or f.source != source or f.t is None:
                continue
            if f.kind == "late" and abs(f.t - t) < tol:
                return True, f.until_t
            if (f.kind == "lost" and f.until_t is not None
                    and f.t + tol < t < f.until_t - tol):
                return True, None
        return False, None

    def skips(self, release_t: float) -> bool:
        """Whether the wall-time run missed the release at ``release_t``."""
        return any(f.kind == "missed" and abs(f.release_t - release_t) < self.tolerance_s
                   for f in self.faults)


class TimingRecords:
    """Each node's timing faults, merged from the heartbeats an observer received.

    Heartbeats may be dropped (telemetry QoS) and come in any order: each lists
    the node's newest faults with the number of the first, later heartbeats (by
    the node's uptime) override an entry (a late sample's release is filled in
    afterwards), and a node's record is complete when every fault its newest
    heartbeat counts is there.
    """

    def __init__(self) -> None:
        self._faults: dict[str, dict[int, tuple[float, TimingFault]]] = {}
        self._newest: dict[str, Heartbeat] = {}

    def add(self, hb: Heartbeat) -> None:
        """Merge one heartbeat."""
        faults = self._faults.setdefault(hb.id, {})
        for i, fault in enumerate(hb.timing_record, start=hb.timing_record_start):
            if i not in faults or faults[i][0] <= hb.uptime_s:
                faults[i] = (hb.uptime_s, fault)
        newest = self._newest.get(hb.id)
        if newest is None or newest.uptime_s <= hb.uptime_s:
            self._newest[hb.id] = hb

    def nodes(self) -> list[str]:
        """Nodes heard from."""
        return sorted(self._newest)

    def record(self, node: str) -> tuple[list[TimingFault], bool]:
        """The node's faults in order (as far as received), and whether that is all of them."""
        faults = self._faults.get(node, {})
        hb = self._newest[node]
        n = len(faults)
        complete = n == hb.timing_faults and all(i in faults for i in range(n))
        return [faults[i][1] for i in sorted(faults)], complete

    def replay(self, node: str, t0: float = 0.0, scale: float = 1.0) -> TimingReplay:
        """The node's record as a lock-step replay (exact up to its first fault if incomplete)."""
        record, complete = self.record(node)
        hb = self._newest[node]
        return TimingReplay.from_record(record, t0, scale, complete=complete,
                                        first_fault_t=hb.first_timing_fault_t)
