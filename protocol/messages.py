"""Pydantic models of every message on the bus, and their msgpack encoding.

Every message carries ``v`` (:data:`PROTOCOL_VERSION`) and ``type`` (its model's
tag). :func:`decode_message` checks both before anything else, so a peer
speaking another protocol version gets a clear :class:`ProtocolError`, not a
validation dump. Arrays are fields of type :data:`Array` and travel as raw
bytes (:mod:`protocol.codec`), checked against the :class:`CodecLimits`
passed to :func:`decode_message`.

Who sends what (keys in :mod:`protocol.keys`):

=========================  ===========================  ===============================
request                    reply                        between
=========================  ===========================  ===============================
AgentInfoRequest           AgentInfo                    coordinator -> agent id
AssignRequest              AssignReply                  coordinator -> agent id
UpdateRequest              AssignReply                  coordinator -> agent id
SolveRequest               PieceReply / TraceReply /    coordinator -> agent id
                           PointReply / PrimalReply /
                           RecenterReply / ValueReply /
                           InteriorReply
SolveProblemRequest        SolveReply                   client -> coordinator
UpdateProblemRequest       SolveReply                   client -> coordinator
StatusRequest              CoordinatorStatus            client -> coordinator
(any)                      ErrorReply                   on failure
SampleMsg                  (published)                  periodic samples, heartbeats
Progress                   (published)                  one per coordination round
=========================  ===========================  ===============================

Requests that change state carry a ``request_id``; servers answer a repeated
id from a cache of recent replies instead of acting twice (retries after a
lost reply are therefore safe).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationError,
    ValidationInfo,
)

from protocol.codec import (
    DEFAULT_LIMITS,
    CodecLimits,
    ProtocolError,
    decode_array,
    encode_array,
    frame,
    packb,
    unframe,
    unpackb,
)
from protocol.rejections import sender_of

#: Version of the wire protocol; bumped on any incompatible change of a message.
PROTOCOL_VERSION = 4

#: Methods an agent serves (same names as :data:`coordinator.transport.AGENT_METHODS`).
AgentMethod = Literal["piece", "trace", "point", "augmented", "primal", "recenter", "support",
                      "ray", "interior"]

#: Error kinds carried by :class:`ErrorReply` (those of ``agents.qp.errors.AgentError`` and more).
ErrorKind = Literal["infeasible", "solver", "timeout", "protocol", "not_assigned", "busy",
                    "internal", "no_agents", "invalid_problem", "agent_lost", "bad_reply"]


def _validate_array(value: Any, info: ValidationInfo) -> np.ndarray:
    if isinstance(value, np.ndarray):
        arr = value
        if arr.dtype.kind not in "fiub":
            raise ValueError(f"dtype {arr.dtype} cannot be sent")
        return arr
    if isinstance(value, dict):
        limits = (info.context or {}).get("limits", DEFAULT_LIMITS)
        try:
            return decode_array(value, limits)
        except ProtocolError as exc:
            raise ValueError(exc.detail) from None
    if isinstance(value, list | tuple | float | int) and not isinstance(value, bool):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError, OverflowError):
            raise ValueError("expected a numeric array (nested lists of numbers)") from None
        if arr.ndim > DEFAULT_LIMITS.max_ndim or np.isnan(arr).any():
            raise ValueError("a list array must hold numbers (no NaN), at most "
                             f"{DEFAULT_LIMITS.max_ndim} dimensions")
        return arr
    raise ValueError(f"expected an array, got {type(value).__name__}")


#: A setting's value that names a choice (``ParametricSettings.cold_start``).
SettingName = Annotated[str, Field(max_length=64)]

#: A numpy array field: raw bytes on the wire, checked on decode.
Array = Annotated[
    np.ndarray,
    PlainValidator(_validate_array),
    PlainSerializer(lambda a: encode_array(a), return_type=dict),
]


class Message(BaseModel):
    """Base of all messages: protocol version, type tag and the sender's name.

    ``sender`` is what the sending process calls itself (coordinator name,
    agent id, client name); it is informational, for logs and rejection
    counts, never a credential (access control is the router's job).
    """

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    v: int = PROTOCOL_VERSION
    type: str
    sender: str | None = Field(default=None, max_length=128)


# ----------------------------------------------------------------- numerics payloads


class MatrixMsg(BaseModel):
    """A dense or CSR matrix."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    format: Literal["dense", "csr"]
    shape: tuple[int, int]
    dense: Array | None = None
    indptr: Array | None = None
    indices: Array | None = None
    data: Array | None = None


class SubproblemMsg(BaseModel):
    """A :class:`protocol.problem.Subproblem`."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    name: str
    H: MatrixMsg
    f: Array
    A: MatrixMsg
    b: Array
    Aeq: MatrixMsg
    beq: Array
    lb: Array
    ub: Array
    M: MatrixMsg


class ProblemMsg(BaseModel):
    """A :class:`protocol.problem.CoupledProblem`."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    subproblems: list[SubproblemMsg]
    n: Array
    meta: dict[str, Any] = Field(default_factory=dict)


class SubproblemSummary(BaseModel):
    """What an agent holds of one subproblem: name, content digest and touched rows."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    name: str
    digest: str
    rows: Array
    n_vars: int


class PieceMsg(BaseModel):
    """An :class:`agents.qp.piece.DualPiece`."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    agent: str
    rows: Array
    lam: Array
    value: float
    gradient: Array
    Q: Array
    changes: int = 0
    regularized: bool = False


class TraceMsg(BaseModel):
    """An :class:`agents.qp.piece.DualTrace` (the local dual along a ray)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    agent: str
    rows: Array
    t: Array
    coupling: Array
    rate: Array
    value: Array
    V: Array
    sign: Array
    segment: Array
    t_reached: float


class PointMsg(BaseModel):
    """An :class:`agents.qp.piece.DualPoint`."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    agent: str
    rows: Array
    value: float
    gradient: Array
    x: Array


class PrimalMsg(BaseModel):
    """An :class:`agents.qp.piece.PrimalReport`."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    agent: str
    x: Array
    objective: float
    coupling: Array
    kkt_residual: float


class SchurBlockMsg(BaseModel):
    """An :class:`agents.qp.interior_point.SchurBlock` (one interior-point iteration)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    agent: str
    rows: Array
    lam: Array
    hessian: Array
    shift: Array
    centring: Array
    coupling: Array
    gap: float
    pairs: int
    residual: float
    cost: float
    primal_step: float
    dual_step: float
    piece: PieceMsg | None = None


class VectorUpdate(BaseModel):
    """New vectors of one subproblem (``None`` keeps the current one)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    name: str
    f: Array | None = None
    b: Array | None = None
    beq: Array | None = None
    lb: Array | None = None
    ub: Array | None = None
    #: For receding-horizon problems: for every stacked row the previous problem's row it
    #: continues (the agent tries the previous active set moved by it first).
    shift: Array | None = None


class ResultMsg(BaseModel):
    """A :class:`coordinator.result.SolveResult` (``info`` restricted to plain data)."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True)

    method: str
    status: str
    objective: float | None = None
    x: list[Array] = Field(default_factory=list)
    lam: Array | None = None
    iterations: int = 0
    effective_iterations: float = 0.0
    solve_time_s: float = 0.0
    coupling_residual: float = float("nan")
    message: str = ""
    info: dict[str, Any] = Field(default_factory=dict)


# ----------------------------------------------------------------- agent messages


class AgentInfoRequest(Message):
    """Ask an agent id who it is and what it holds."""

    type: Literal["agent_info_request"] = "agent_info_request"


class AgentInfo(Message):
    """Registration data of an agent id (reply to :class:`AgentInfoRequest`)."""

    type: Literal["agent_info"] = "agent_info"
    agent_id: str
    pid: int
    host: str
    problem_id: str | None = None
    owner: str | None = None
    subproblems: list[SubproblemSummary] = Field(default_factory=list)
    solves: int = 0


class AssignRequest(Message):
    """Problem assignment: the subproblems an agent id is to serve from now on."""

    type: Literal["assign"] = "assign"
    request_id: str
    problem_id: str
    coordinator: str | None = None
    subproblems: list[SubproblemMsg]
    settings: dict[str, float | int | bool] = Field(default_factory=dict)
    keep: list[str] = Field(default_factory=list)


class UpdateRequest(Message):
    """Parameter update of assigned subproblems (structure and factorizations kept)."""

    type: Literal["update"] = "update"
    request_id: str
    problem_id: str
    new_problem_id: str
    updates: list[VectorUpdate]


class AssignReply(Message):
    """Acknowledgement of an assignment or update."""

    type: Literal["assign_reply"] = "assign_reply"
    request_id: str
    agent_id: str
    problem_id: str
    subproblems: list[SubproblemSummary]


class SolveRequest(Message):
    """Solve request to one subproblem of an agent id (lambda in its own coordinates)."""

    type: Literal["solve"] = "solve"
    request_id: str
    problem_id: str
    subproblem: str
    method: AgentMethod
    lam: Array | None = None
    commit: float | None = None
    direction: Array | None = None
    t_end: float | None = None
    max_changes: int | None = None
    slope_rest: float | None = None
    extend: bool = False
    target: Array | None = None
    rho: float | None = None
    mu: float | None = None
    piece_at: Array | None = None


class PieceReply(Message):
    """Reply to a ``piece`` request: the exact quadratic piece at the requested point."""

    type: Literal["piece"] = "piece"
    request_id: str
    piece: PieceMsg


class TraceReply(Message):
    """Reply to a ``trace`` request: the local dual along the ray."""

    type: Literal["trace"] = "trace"
    request_id: str
    trace: TraceMsg


class PointReply(Message):
    """Reply to a ``point`` or ``augmented`` request."""

    type: Literal["point"] = "point"
    request_id: str
    point: PointMsg


class PrimalReply(Message):
    """Reply to a ``primal`` request."""

    type: Literal["primal"] = "primal"
    request_id: str
    report: PrimalMsg


class InteriorReply(Message):
    """Reply to an ``interior`` request: the agent's block of the reduced Newton system."""

    type: Literal["interior"] = "interior"
    request_id: str
    block: SchurBlockMsg


class RecenterReply(Message):
    """Reply to a ``recenter`` request."""

    type: Literal["recenter"] = "recenter"
    request_id: str
    step: float


class ValueReply(Message):
    """Reply to a ``support`` request: one number."""

    type: Literal["value"] = "value"
    request_id: str
    value: float


class ErrorReply(Message):
    """Failure of any request."""

    type: Literal["error"] = "error"
    request_id: str | None = None
    agent: str | None = None
    kind: str
    detail: str


class SampleMsg(Message):
    """Envelope of one periodic sample (see :mod:`protocol.samples`)."""

    type: Literal["sample"] = "sample"
    topic: str
    source: str
    seq: int = Field(ge=0)
    t: float = Field(allow_inf_nan=False)
    period_s: float = Field(gt=0, allow_inf_nan=False)
    payload_type: str
    body: dict[str, Any]


class Progress(Message):
    """One coordination round of the running solve."""

    type: Literal["progress"] = "progress"
    request_id: str
    iteration: int
    residual: float
    dual: float
    effective: float


# ----------------------------------------------------------------- client messages


class SolveProblemRequest(Message):
    """Client request: assign this problem to the agents and solve it."""

    type: Literal["solve_problem"] = "solve_problem"
    request_id: str
    problem: ProblemMsg
    #: Coordinator settings (numbers, flags and short names such as ``cold_start``).
    settings: dict[str, float | int | bool | SettingName] = Field(default_factory=dict)
    agent_settings: dict[str, float | int | bool] = Field(default_factory=dict)
    lam0: Array | None = None
    agents: int | None = Field(default=None, ge=1, le=100_000)
    discover_timeout_s: float = Field(default=30.0, ge=0.0, le=86_400.0, allow_inf_nan=False)


class UpdateProblemRequest(Message):
    """Client request: new vectors of the assigned problem, then a warm-started solve."""

    type: Literal["update_problem"] = "update_problem"
    request_id: str
    updates: list[VectorUpdate] = Field(default_factory=list)
    n: Array | None = None
    warm_start: bool = True


class SolveReply(Message):
    """Result of a client's solve or update."""

    type: Literal["solve_reply"] = "solve_reply"
    request_id: str
    result: ResultMsg


class StatusRequest(Message):
    """Client request: coordinator status."""

    type: Literal["status_request"] = "status_request"


class AgentStatus(BaseModel):
    """What the coordinator knows of one agent id."""

    model_config = ConfigDict(extra="forbid")

    id: str
    alive: bool
    heartbeat_age_s: float | None = None
    subproblems: list[str] = Field(default_factory=list)


class CoordinatorStatus(Message):
    """Reply to :class:`StatusRequest`."""

    type: Literal["coordinator_status"] = "coordinator_status"
    deployment: str
    name: str = "main"
    pid: int
    problem_id: str | None = None
    agents: list[AgentStatus] = Field(default_factory=list)
    solves: int = 0
    last_status: str | None = None
    rejected: dict[str, Any] = Field(default_factory=dict)
    lost_agents: list[str] = Field(default_factory=list)


# ----------------------------------------------------------------- encoding

_MODELS: dict[str, type[Message]] = {}
for _cls in list(globals().values()):
    if isinstance(_cls, type) and issubclass(_cls, Message) and _cls is not Message:
        _MODELS[_cls.model_fields["type"].default] = _cls

#: Message type tag -> model class.
MESSAGE_TYPES: dict[str, type[Message]] = dict(_MODELS)

M = TypeVar("M", bound=Message)


def encode_message(message: Message) -> bytes:
    """Encode a message as msgpack bytes.

    Raises
    ------
    ProtocolError
        If a field cannot be encoded (e.g. an array of a disallowed dtype).
    """
    try:
        doc = message.model_dump(mode="python")
    except ProtocolError:
        raise
    except Exception as exc:  # pydantic wraps serializer errors
        cause = exc.__cause__ or exc
        raise ProtocolError(f"cannot encode {message.type}: {cause}") from exc
    return frame(packb(doc))


def decode_message(
    data: bytes | bytearray | memoryview,
    expected: type[M] | tuple[type[Message], ...] | None = None,
    limits: CodecLimits | None = None,
) -> Message:
    """Decode and validate one message.

    Parameters
    ----------
    data : bytes
        Encoded message.
    expected : message class or tuple of classes, optional
        Accepted types (``None`` accepts any). :class:`ErrorReply` is always
        accepted, so that a caller can turn it into its own error.
    limits : CodecLimits, optional
        Size limits (default :data:`protocol.codec.DEFAULT_LIMITS`).

    Returns
    -------
    Message

    Raises
    ------
    ProtocolError
        On wrong version, unknown or unexpected type, or invalid content.
    """
    limits = limits or DEFAULT_LIMITS
    doc = unpackb(unframe(data, limits), limits)
    try:
        return _validate_doc(doc, expected, limits)
    except ProtocolError as exc:
        exc.sender = sender_of(doc)
        raise


def _validate_doc(doc: Any, expected: type[M] | tuple[type[Message], ...] | None,
                  limits: CodecLimits) -> Message:
    if not isinstance(doc, dict):
        raise ProtocolError(f"a message must be a map, got {type(doc).__name__}")
    version = doc.get("v")
    if version != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {version!r} is not supported (this side speaks "
            f"{PROTOCOL_VERSION}); run the same paracoord version everywhere", "v"
        )
    tag = doc.get("type")
    cls = _MODELS.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message type {tag!r}", "type")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed and cls is not ErrorReply:
            names = ", ".join(c.model_fields["type"].default for c in allowed)
            raise ProtocolError(f"expected a message of type {names}, got {tag!r}", "type")
    try:
        return cls.model_validate(doc, context={"limits": limits})
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ())) or None
        msg = str(first.get("msg", "invalid"))
        msg = msg.removeprefix("Value error, ")
        raise ProtocolError(f"invalid {tag} message: {msg}", where) from None
