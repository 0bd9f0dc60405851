"""Agents behind one interface (see :mod:`vlmagent.agents.base`): ``make_agent(kind, env=...)``."""

from __future__ import annotations

from typing import Any

from vlmagent.errors import VlmAgentError

AGENT_KINDS = ("vlm", "cnn", "random")


def make_agent(
    kind: str, *, env: str, env_options: dict[str, Any] | None = None, **options: Any
) -> Any:
    """Build an agent for env ``env``.

    ``kind`` is ``vlm`` (options: the fields of :class:`vlmagent.agents.vlm.VLMConfig`),
    ``cnn`` (options: ``image_size``, ``hidden_size``) or ``random`` (no options).
    The action names come from the env and its ``env_options``.
    """
    from vlmagent.envs import action_names

    names = action_names(env, **(env_options or {}))
    if kind == "random":
        if options:
            raise VlmAgentError(f"the random agent takes no options, got {sorted(options)}")
        from vlmagent.agents.random import RandomAgent

        return RandomAgent(names)
    if kind == "cnn":
        from vlmagent.agents.cnn import CNNAgent

        return CNNAgent(names, **options)
    if kind == "vlm":
        from vlmagent.agents.vlm import VLMAgent, VLMConfig

        return VLMAgent.from_config(VLMConfig(**options), names)
    raise VlmAgentError(f"unknown agent {kind!r}; choose one of {', '.join(AGENT_KINDS)}")
