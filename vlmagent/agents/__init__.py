"""Agents behind one interface (see :mod:`vlmagent.agents.base`): ``make_agent(kind, env=...)``.

:data:`AGENTS` is the one registry of agent kinds: the CLI, checkpoints and the grid all
look kinds up here.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from vlmagent.errors import VlmAgentError


@dataclass(frozen=True)
class AgentKind:
    """One kind of agent: where its class lives and whether PPO trains it."""

    name: str
    module: str
    class_name: str
    trains: bool
    """Has trainable weights (``vlm``, ``cnn``); ``random`` has none."""

    def load_class(self) -> Any:
        return getattr(importlib.import_module(self.module), self.class_name)


AGENTS: dict[str, AgentKind] = {
    "vlm": AgentKind("vlm", "vlmagent.agents.generate", "VLMPolicies", trains=True),
    "cnn": AgentKind("cnn", "vlmagent.agents.cnn", "CNNAgent", trains=True),
    "random": AgentKind("random", "vlmagent.agents.random", "RandomAgent", trains=False),
}
AGENT_KINDS = tuple(AGENTS)


def agent_kind(name: str, what: str = "agent") -> AgentKind:
    """The registered kind ``name``, or a one-line error naming the known ones."""
    if name not in AGENTS:
        raise VlmAgentError(f"unknown {what} {name!r}; choose one of {', '.join(AGENTS)}")
    return AGENTS[name]


def make_agent(
    kind: str, *, env: str, env_options: dict[str, Any] | None = None, seed: int = 0,
    **options: Any
) -> Any:
    """Build an agent for env ``env``.

    ``kind`` is ``vlm`` (options: the fields of :class:`vlmagent.agents.vlm.VLMConfig`),
    ``cnn`` (options: the fields of :class:`vlmagent.agents.config.CNNConfig`) or
    ``random`` (no options).
    The action names come from the env and its ``env_options``. ``seed`` seeds the VLM's
    freshly initialised heads (the CNN's weights follow the global RNG, seeded by the
    caller).
    """
    from vlmagent.envs import action_names

    cls = agent_kind(kind).load_class()
    names = action_names(env, **(env_options or {}))
    if kind == "random" and options:
        raise VlmAgentError(f"the random agent takes no options, got {sorted(options)}")
    if kind == "vlm":
        from vlmagent.agents.vlm import VLMConfig

        return cls.from_config(VLMConfig(**options), names, seed=seed)
    return cls(names, **options)
