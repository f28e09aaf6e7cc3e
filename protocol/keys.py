"""The key-expression layout of paracoord on the bus: every key is built here.

All keys live under one root and one *deployment* (a name that separates
independent installations sharing one router)::

    paracoord/<deployment>/
        agent/<id>/info            queryable  AgentInfoRequest      -> AgentInfo
        agent/<id>/assign          queryable  AssignRequest         -> AssignReply
        agent/<id>/update          queryable  UpdateRequest         -> AssignReply
        agent/<id>/solve           queryable  SolveRequest          -> PieceReply | PointReply
                                                                       | PrimalReply
                                                                       | RecenterReply
                                                                       | ErrorReply
        coordinator/solve          queryable  SolveProblemRequest   -> SolveReply | ErrorReply
        coordinator/update         queryable  UpdateProblemRequest  -> SolveReply | ErrorReply
        coordinator/status         queryable  StatusRequest         -> CoordinatorStatus
        coordinator/progress       pub/sub    Progress (one per coordination round)
        status/agent/<id>          pub/sub    Heartbeat (periodic, staleness-tracked)
        status/coordinator         pub/sub    Heartbeat
        alive/agent/<id>           liveliness token of a serving agent id
        alive/coordinator          liveliness token of the coordinator
        alive/router               liveliness token of an embedded router (if it has a deployment)
        topic/<name>/...           pub/sub    periodic references, set-points and plant
                                              states of later agent types (hierarchical
                                              layers, UAV planners): free payloads,
                                              tracked with :class:`protocol.bus.LatestValue`

An agent id is one bus endpoint; it may host several subproblems (the solve
request names the subproblem). Names (deployment, ids, topics) are restricted
to ``[A-Za-z0-9_.-]`` so that they can never contain key-expression syntax
(``*``, ``$``, ``/``, ``?``, ``#``).

Wildcards: ``*`` matches one chunk, ``**`` any number (also zero) of chunks;
:func:`matches` implements exactly this subset for the in-process bus.
"""

from __future__ import annotations

import re

ROOT = "paracoord"

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")

__all__ = [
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
    "alive_router",
    "check_name",
    "coordinator_progress",
    "coordinator_solve",
    "coordinator_status",
    "coordinator_status_topic",
    "coordinator_update",
    "id_from_alive_key",
    "matches",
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


def agent_status(deployment: str, agent_id: str) -> str:
    """Topic of an agent id's periodic heartbeat."""
    return f"{_base(deployment)}/status/agent/{check_name(agent_id, 'agent id')}"


def agent_status_all(deployment: str) -> str:
    """Wildcard over all agents' heartbeat topics."""
    return f"{_base(deployment)}/status/agent/*"


def coordinator_solve(deployment: str) -> str:
    """Client queryable: solve a whole problem."""
    return f"{_base(deployment)}/coordinator/solve"


def coordinator_update(deployment: str) -> str:
    """Client queryable: parameter update of the assigned problem, then a warm-started solve."""
    return f"{_base(deployment)}/coordinator/update"


def coordinator_status(deployment: str) -> str:
    """Client queryable: coordinator status (agents seen, their staleness, last result)."""
    return f"{_base(deployment)}/coordinator/status"


def coordinator_progress(deployment: str) -> str:
    """Topic of per-round progress of the running solve."""
    return f"{_base(deployment)}/coordinator/progress"


def coordinator_status_topic(deployment: str) -> str:
    """Topic of the coordinator's periodic heartbeat."""
    return f"{_base(deployment)}/status/coordinator"


def alive_agent(deployment: str, agent_id: str) -> str:
    """Liveliness token of a serving agent id."""
    return f"{_base(deployment)}/alive/agent/{check_name(agent_id, 'agent id')}"


def alive_agents_prefix(deployment: str) -> str:
    """Prefix under which all agents' liveliness tokens live (query ``prefix + '/*'``)."""
    return f"{_base(deployment)}/alive/agent"


def alive_coordinator(deployment: str) -> str:
    """Liveliness token of the coordinator."""
    return f"{_base(deployment)}/alive/coordinator"


def alive_router(deployment: str) -> str:
    """Liveliness token of an embedded router started for ``deployment``."""
    return f"{_base(deployment)}/alive/router"


def id_from_alive_key(deployment: str, key: str) -> str | None:
    """Agent id of a liveliness key from :func:`alive_agent`, or ``None`` if it is not one."""
    prefix = alive_agents_prefix(deployment) + "/"
    if not key.startswith(prefix):
        return None
    rest = key[len(prefix):]
    return rest if _NAME.match(rest) else None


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
