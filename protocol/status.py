"""The heartbeat every live process role publishes on ``status/<kind>/<id>``.

One payload for every kind (QP agents, coordinators, periodic nodes): who and
where it is, how its periodic work goes (steps, overruns, missed releases,
step times), how each of its inputs goes (samples received, gaps, reordering,
rejected samples, the age of samples on arrival, staleness and when it was
detected), and a few role-specific fields (a QP agent's problem id and
subproblems). It travels as a stamped sample (:mod:`protocol.samples`), so its
age is measured from its own time.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from protocol.samples import Payload

__all__ = ["TIMING_RECORD_WINDOW", "Heartbeat", "InputStatus", "TimingFault"]

FieldValue = str | int | float | bool | list[str] | None

#: Timing faults a heartbeat lists at most (the newest; 64 encode in about 0.3 ms).
TIMING_RECORD_WINDOW = 64


class InputStatus(BaseModel):
    """How one input port of a node is fed.

    Attributes
    ----------
    port, topic : str
        The node's name for the input, and the topic it reads.
    received : int
        Samples accepted.
    gaps : int
        Samples missing between accepted ones (sequence numbers skipped).
    reordered : int
        Samples that arrived with a sequence number not above the last one (ignored).
    rejected : int
        Samples that failed to decode (wrong type, invalid field, ...).
    max_arrival_age_s : float or None
        Largest age of a sample when it arrived (its staleness on delivery).
    last_t : float or None
        Time of the newest sample.
    source : str or None
        Node that published the newest sample.
    stale : bool
        No sample newer than the staleness bound.
    stale_detected_t : float or None
        When the current (or last) staleness was detected.
    stale_events : int
        How often the input went stale.
    late : int
        Samples that arrived after a release that, in a lock-step run, would have
        read them (stamped before that release's time).
    read_ahead : int
        Releases that read a sample stamped after their own time (a release that
        ran late and saw a sample a lock-step run would not have shown it).
    """

    model_config = ConfigDict(extra="forbid")

    port: str
    topic: str
    received: int = 0
    gaps: int = 0
    reordered: int = 0
    rejected: int = 0
    max_arrival_age_s: float | None = None
    last_t: float | None = None
    source: str | None = None
    stale: bool = False
    stale_detected_t: float | None = None
    stale_events: int = 0
    late: int = 0
    read_ahead: int = 0


class TimingFault(BaseModel):
    """One way in which a node's inputs differed from a lock-step run's.

    Attributes
    ----------
    kind : {"late", "lost", "missed", "read_ahead"}
        ``late``: a sample arrived after a release stamped later than it;
        ``lost``: samples of one source between two received ones never came,
        while a release that may have wanted them ran; ``missed``: a release was
        skipped; ``read_ahead``: a release read a sample stamped after its own
        time (this one cannot be replayed in lock-step).
    release_t : float
        The first release concerned.
    port, source : str or None
        Input port and publisher (``late``, ``lost``).
    t : float or None
        ``late``: the sample's stamp; ``lost``: the stamp of the last sample
        received before the loss.
    until_t : float or None
        ``late``: the release from which the sample was seen (``None``: never,
        a newer one came first or the node stopped); ``lost``: the stamp of the
        first sample received after the loss.
    """

    model_config = ConfigDict(extra="forbid")

    kind: Literal["late", "lost", "missed", "read_ahead"]
    release_t: float
    port: str | None = None
    source: str | None = None
    t: float | None = None
    until_t: float | None = None


class Heartbeat(Payload):
    """Periodic status of one live role.

    Attributes
    ----------
    kind, id : str
        Node kind (:data:`protocol.keys.NODE_KINDS`) and name.
    pid, host : int, str
        Process and host.
    uptime_s : float
        Seconds since the role started.
    period_s : float or None
        Period of its periodic work (``None`` for request responders).
    steps, overruns, missed : int
        Steps run; releases at which the previous step was still running;
        releases skipped because of that (never skipped silently).
    max_step_s, mean_step_s : float
        Step times.
    timing_faults : int
        Releases whose inputs may differ from a lock-step run's: a missed
        release, a late sample, a sample read ahead, a sample lost in between
        (from the node's ``timing_from_s`` on).
    first_timing_fault_t : float or None
        Time of the earliest of those releases: up to it, the node saw what a
        lock-step run of the same nodes would have shown it.
    timing_record : list of TimingFault
        The newest timing faults (at most :data:`TIMING_RECORD_WINDOW`): an
        observer that merges the windows of successive heartbeats
        (:class:`runtime.replay.TimingRecords`) has every fault as long as it
        misses no more than a window's worth, and can replay the run in lock-step.
    timing_record_start : int
        Number of the first listed fault among all the node recorded (from 0).
    inputs : list of InputStatus
        One entry per input port.
    fields : dict
        Role-specific values (e.g. ``problem_id``, ``subproblems``, ``solves``).
    """

    kind: str
    id: str
    pid: int
    host: str
    uptime_s: float
    period_s: float | None = None
    steps: int = 0
    overruns: int = 0
    missed: int = 0
    max_step_s: float = 0.0
    mean_step_s: float = 0.0
    timing_faults: int = 0
    first_timing_fault_t: float | None = None
    timing_record: list[TimingFault] = Field(default_factory=list)
    timing_record_start: int = 0
    inputs: list[InputStatus] = Field(default_factory=list)
    fields: dict[str, FieldValue] = Field(default_factory=dict)
