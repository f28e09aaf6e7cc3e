"""The key-expression layout of paracoord on the bus: every key is built here.

All keys live under one root and one *deployment* (a name that separates
independent installations sharing one router)::

    paracoord/<deployment>/
        agent/<id>/info              queryable  AgentInfoRequest      -> AgentInfo
        agent/<id>/assign            queryable  AssignRequest         -> AssignReply
        agent/<id>/update            queryable  UpdateRequest         -> AssignReply
        agent/<id>/solve             queryable  SolveRequest          -> PieceReply | PointReply
                                                                         | PrimalReply
                                                                         | RecenterReply
                                                                         | InteriorReply
                                                                         | ErrorReply
        coordinator/<name>/solve     queryable  SolveProblemRequest   -> SolveReply | ErrorReply
        coordinator/<name>/update    queryable  UpdateProblemRequest  -> SolveReply | ErrorReply
        coordinator/<name>/status    queryable  StatusRequest         -> CoordinatorStatus
        coordinator/<name>/progress  pub/sub    Progress (one per coordination round)
        status/<kind>/<id>           pub/sub    Heartbeat sample (periodic, stamped)
        alive/<kind>/<id>            liveliness token of every live role
        topic/<name>/...             pub/sub    stamped samples of periodic nodes
                                                (references, set-points, plant states)

``<kind>`` is one of :data:`NODE_KINDS`: the liveliness token says what a role
is, so that discovery of QP agents (:func:`alive_prefix` with ``"qp_agent"``)
never sees a planner or a simulator. Several coordinators share a deployment
under distinct names (default :data:`DEFAULT_COORDINATOR`). An agent id is one
bus endpoint; it may host several subproblems (the solve request names the
subproblem). Names (deployment, ids, coordinator names, topics) are restricted
to ``[A-Za-z0-9_.-]`` so that they can never contain key-expression syntax
(``*``, ``$``, ``/``, ``?``, ``#``).

Wildcards: ``*`` matches one chunk, ``**`` any number (also zero) of chunks;
:func:`matches` implements exactly this subset for the in-process bus.
"""

from __future__ import annotations

import re

ROOT = "paracoord"

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")

#: What a live role is. Liveliness tokens and heartbeats are filed under their kind.
NODE_KINDS = (
    "qp_agent",      # local QP agent of parametric coordination (answers piece requests)
    "coordinator",   # coordinator service (assigns subproblems, runs the Newton loop)
    "router",        # embedded Zenoh router
    "controller",    # periodic controller (e.g. a hierarchical upper layer)
    "planner",       # periodic planner (e.g. a hybrid MPC of a UAV)
    "stabilizer",    # periodic low-level controller (e.g. a UAV's linear MPC)
    "simulator",     # plant simulator publishing measured states
    "node",          # any other periodic node
)

#: Name of the coordinator when none is given.
DEFAULT_COORDINATOR = "main"

__all__ = [
    "DEFAULT_COORDINATOR",
    "NODE_KINDS",
    "ROOT",
    "KeyExprError",
    "agent_assign",
    "agent_info",
    "agent_solve",
    "agent_status",
    "agent_status_all",
    "agent_update",
    "alive_agent",
    "alive_agents_prefix",
    "alive_coordinator",
    "alive_key",
    "alive_prefix",
    "alive_router",
    "check_kind",
    "check_name",
    "coordinator_progress",
    "coordinator_solve",
    "coordinator_status",
    "coordinator_status_topic",
    "coordinator_update",
    "id_from_alive_key",
    "matches",
    "parse_alive_key",
    "status_key",
    "topic",
]


class KeyExprError(ValueError):
    """An invalid name for a key-expression chunk."""


def check_name(name: str, what: str = "name") -> str:
    """Return ``name`` if it is a valid key chunk, else raise :class:`KeyExprError`.

    Parameters
    ----------
    name : str
        Deployment, agent id or topic chunk.
    what : str
        What the name is, for the error message.
    """
    if not isinstance(name, str) or not _NAME.match(name):
        raise KeyExprError(
            f"invalid {what} {name!r}: use letters, digits, '_', '.' and '-' only"
        )
    return name


def _base(deployment: str) -> str:
    return f"{ROOT}/{check_name(deployment, 'deployment')}"


def agent_info(deployment: str, agent_id: str) -> str:
    """Queryable of an agent id answering who it is and what it holds."""
    return f"{_base(deployment)}/agent/{check_name(agent_id, 'agent id')}/info"


def agent_assign(deployment: str, agent_id: str) -> str:
    """Queryable receiving the subproblems an agent id is to serve."""
    return f"{_base(deployment)}/agent/{check_name(agent_id, 'agent id')}/assign"


def agent_update(deployment: str, agent_id: str) -> str:
    """Queryable receiving parameter updates (new f, b, beq, lb, ub) of assigned subproblems."""
    return f"{_base(deployment)}/agent/{check_name(agent_id, 'agent id')}/update"


def agent_solve(deployment: str, agent_id: str) -> str:
    """Queryable answering solve requests (piece, point, augmented, primal, recenter)."""
    return f"{_base(deployment)}/agent/{check_name(agent_id, 'agent id')}/solve"


def check_kind(kind: str) -> str:
    """Return ``kind`` if it is one of :data:`NODE_KINDS`, else raise :class:`KeyExprError`."""
    if kind not in NODE_KINDS:
        raise KeyExprError(f"unknown node kind {kind!r}; known: {', '.join(NODE_KINDS)}")
    return kind


def _coordinator(deployment: str, name: str) -> str:
    return f"{_base(deployment)}/coordinator/{check_name(name, 'coordinator name')}"


def coordinator_solve(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Client queryable of coordinator ``name``: solve a whole problem."""
    return f"{_coordinator(deployment, name)}/solve"


def coordinator_update(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Client queryable: parameter update of the assigned problem, then a warm-started solve."""
    return f"{_coordinator(deployment, name)}/update"


def coordinator_status(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Client queryable: coordinator status (agents seen, their staleness, last result)."""
    return f"{_coordinator(deployment, name)}/status"


def coordinator_progress(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Topic of per-round progress of the running solve."""
    return f"{_coordinator(deployment, name)}/progress"


def status_key(deployment: str, kind: str, node_id: str) -> str:
    """Topic of the heartbeat of role ``node_id`` of ``kind``."""
    return f"{_base(deployment)}/status/{check_kind(kind)}/{check_name(node_id, 'node id')}"


def coordinator_status_topic(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Topic of the heartbeat of coordinator ``name``."""
    return status_key(deployment, "coordinator", name)


def agent_status(deployment: str, agent_id: str) -> str:
    """Topic of a QP agent id's heartbeat."""
    return status_key(deployment, "qp_agent", agent_id)


def agent_status_all(deployment: str) -> str:
    """Wildcard over all QP agents' heartbeat topics."""
    return f"{_base(deployment)}/status/qp_agent/*"


def alive_key(deployment: str, kind: str, node_id: str) -> str:
    """Liveliness token of role ``node_id`` of ``kind``."""
    return f"{_base(deployment)}/alive/{check_kind(kind)}/{check_name(node_id, 'node id')}"


def alive_prefix(deployment: str, kind: str | None = None) -> str:
    """Prefix of the liveliness tokens of one ``kind`` (``None``: of every kind)."""
    base = f"{_base(deployment)}/alive"
    return base if kind is None else f"{base}/{check_kind(kind)}"


def parse_alive_key(deployment: str, key: str) -> tuple[str, str] | None:
    """``(kind, id)`` of a key built by :func:`alive_key`, or ``None`` if it is not one."""
    prefix = alive_prefix(deployment) + "/"
    if not key.startswith(prefix):
        return None
    parts = key[len(prefix):].split("/")
    if len(parts) != 2 or parts[0] not in NODE_KINDS or not _NAME.match(parts[1]):
        return None
    return parts[0], parts[1]


def alive_agent(deployment: str, agent_id: str) -> str:
    """Liveliness token of a serving QP agent id."""
    return alive_key(deployment, "qp_agent", agent_id)


def alive_agents_prefix(deployment: str) -> str:
    """Prefix under which the QP agents' liveliness tokens live (and nothing else)."""
    return alive_prefix(deployment, "qp_agent")


def alive_coordinator(deployment: str, name: str = DEFAULT_COORDINATOR) -> str:
    """Liveliness token of coordinator ``name``."""
    return alive_key(deployment, "coordinator", name)


def alive_router(deployment: str, name: str = "router") -> str:
    """Liveliness token of an embedded router started for ``deployment``."""
    return alive_key(deployment, "router", name)


def id_from_alive_key(deployment: str, key: str) -> str | None:
    """QP agent id of a liveliness key, or ``None`` if the key is not a QP agent's."""
    parsed = parse_alive_key(deployment, key)
    return parsed[1] if parsed is not None and parsed[0] == "qp_agent" else None


def topic(deployment: str, *chunks: str) -> str:
    """Free pub/sub topic ``paracoord/<deployment>/topic/<chunk>/...`` for periodic data.

    Chunks may be ``*`` or ``**`` to subscribe to many topics.
    """
    if not chunks:
        raise KeyExprError("a topic needs at least one chunk")
    parts = [c if c in ("*", "**") else check_name(c, "topic chunk") for c in chunks]
    return f"{_base(deployment)}/topic/" + "/".join(parts)


def matches(pattern: str, key: str) -> bool:
    """Whether the concrete ``key`` matches ``pattern`` (``*`` = one chunk, ``**`` = any).

    Parameters
    ----------
    pattern : str
        Key expression, possibly with ``*`` / ``**`` chunks.
    key : str
        Concrete key (no wildcards).
    """
    return _match(pattern.split("/"), key.split("/"))


def _match(pat: list[str], key: list[str]) -> bool:
    if not pat:
        return not key
    head = pat[0]
    if head == "**":
        return any(_match(pat[1:], key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    if head == "*" or head == key[0]:
        return _match(pat[1:], key[1:])
    return False
