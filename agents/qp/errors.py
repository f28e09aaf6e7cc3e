"""Errors that local agents raise; transports carry them to the coordinator unchanged."""

from __future__ import annotations


class AgentError(RuntimeError):
    """An agent could not answer: infeasible local problem, solver failure, timeout.

    Attributes
    ----------
    agent : str
        Name of the agent.
    kind : str
        ``"infeasible"``, ``"solver"``, ``"timeout"``, ``"protocol"`` or ``"internal"``
        (an exception inside the agent: what an agent process replies over the bus).
    detail : str
        Human-readable explanation.
    """

    def __init__(self, agent: str, kind: str, detail: str) -> None:
        super().__init__(f"agent {agent!r}: {kind}: {detail}")
        self.agent = agent
        self.kind = kind
        self.detail = detail

    def __reduce__(self) -> tuple:
        # Keeps the attributes when the error crosses a process boundary (pickle).
        return (AgentError, (self.agent, self.kind, self.detail))
