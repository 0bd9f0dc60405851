"""The named agents of the grid (``vlmagent compare --agents``): :data:`GRID_AGENTS`.

Each record is one way to run an agent kind of :data:`vlmagent.agents.AGENTS`: its
kind, the VLM policy option it sets, whether PPO trains it, the agent part of its runs'
folder names and the label its runs get in a comparison. The CLI, the grid
(:mod:`vlmagent.grid`), the run names (:mod:`vlmagent.runs`) and the labels
(:mod:`vlmagent.compare.labels`) read them here, so a new grid agent is one record.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class GridAgent:
    """One named agent of the grid."""

    name: str
    """Its name in ``--agents`` and in the grid's cell folders (``ENV/NAME-seedS``)."""
    kind: str
    """Its agent kind (:data:`vlmagent.agents.AGENTS`)."""
    policy: str | None
    """The VLM policy option it sets (``VLMConfig.policy``); None: none (the kind's own
    default, or whatever the options given say)."""
    trains: bool
    """PPO trains it (a train run, then its final policy evaluated); otherwise it is
    evaluated as it starts (zero-shot, random)."""
    run_name: str
    """The agent part of a default run folder's name (``runs/COMMAND/ENV-RUN_NAME-seedS``):
    the same for every record of one kind and policy."""
    label: str
    """What a comparison calls its runs (an evaluated checkpoint of a trained agent adds
    `` (eval)``)."""
    default: bool
    """In the grid when ``--agents`` is not given (the paper's four)."""

    @property
    def options(self) -> dict[str, Any]:
        """The agent options it sets: ``{"policy": ...}``, or none."""
        return {} if self.policy is None else {"policy": self.policy}


GRID_AGENTS: dict[str, GridAgent] = {
    a.name: a
    for a in (
        GridAgent("vlm", "vlm", None, trains=True, run_name="vlm", label="VLM-PPO",
                  default=True),
        GridAgent("zeroshot", "vlm", None, trains=False, run_name="vlm", label="VLM zero-shot",
                  default=True),
        GridAgent("cnn", "cnn", None, trains=True, run_name="cnn", label="CNN-PPO",
                  default=True),
        GridAgent("random", "random", None, trains=False, run_name="random", label="Random",
                  default=True),
        GridAgent("vlm-gen", "vlm", "generate", trains=True, run_name="vlm-gen",
                  label="VLM-gen-PPO", default=False),
        GridAgent("zeroshot-gen", "vlm", "generate", trains=False, run_name="vlm-gen",
                  label="VLM-gen zero-shot", default=False),
    )
}
#: The grid's agents when ``--agents`` is not given.
DEFAULT_GRID_AGENTS = tuple(name for name, a in GRID_AGENTS.items() if a.default)


def grid_agent(kind: str, policy: Any = None, *, trains: bool | None = None) -> GridAgent | None:
    """The record of agent ``kind`` with VLM policy ``policy`` (None when the agent has no
    policy option), one that trains or not when ``trains`` is given; a policy no record
    names is the kind's own default (its record without a policy). None when no record
    fits."""
    fits = [a for a in GRID_AGENTS.values()
            if a.kind == kind and (trains is None or a.trains == trains)]
    named = [a for a in fits if a.policy is not None and a.policy == policy]
    plain = [a for a in fits if a.policy is None]
    return (named or plain or [None])[0]


def recorded_policy(description: Mapping[str, Any]) -> Any:
    """The VLM policy option an ``Agent.describe()`` dict (or a run's ``config.json``
    ``agent``) records: its ``config``'s ``policy``; None for an agent without one."""
    return (description.get("config") or {}).get("policy")


def kinds(*, trains: bool) -> tuple[str, ...]:
    """The agent kinds of the records that train (``vlmagent train --agent``) or do not
    (``vlmagent zeroshot --agent``), in table order."""
    return tuple(dict.fromkeys(a.kind for a in GRID_AGENTS.values() if a.trains == trains))


def policy_help() -> str:
    """The records that set a policy, for ``--agents``'s help: ``NAMES: the KIND with
    --policy POLICY`` per (kind, policy)."""
    groups: dict[tuple[str, str], list[str]] = {}
    for a in GRID_AGENTS.values():
        if a.policy is not None:
            groups.setdefault((a.kind, a.policy), []).append(a.name)
    return "; ".join(f"{', '.join(names)}: the {kind.upper()} with --policy {policy}"
                     for (kind, policy), names in groups.items())
