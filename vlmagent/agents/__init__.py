"""Agents behind one interface (see :mod:`vlmagent.agents.base`): ``make_agent(kind, env=...)``.

:data:`AGENTS` is the one registry of agent kinds: the CLI, checkpoints and the grid all
look kinds up here. :func:`build_agent` is the one factory of agents: a fresh run's, a
resumed run's and an evaluated checkpoint's are all made by it.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmagent.errors import VlmAgentError, first_line


@dataclass(frozen=True)
class AgentKind:
    """One kind of agent: where its class lives, whether PPO trains it, which settings it takes."""

    name: str
    module: str
    class_name: str
    trains: bool
    """Has trainable weights (``vlm``, ``cnn``); ``random`` has none."""
    settings: str | None
    """The group of settings its options come from (the CLI's option group of that name:
    ``vlm``, ``cnn``); None: it takes no options."""

    def load_class(self) -> Any:
        return getattr(importlib.import_module(self.module), self.class_name)


AGENTS: dict[str, AgentKind] = {
    "vlm": AgentKind("vlm", "vlmagent.agents.generate", "VLMPolicies", trains=True,
                     settings="vlm"),
    "cnn": AgentKind("cnn", "vlmagent.agents.cnn", "CNNAgent", trains=True, settings="cnn"),
    "random": AgentKind("random", "vlmagent.agents.random", "RandomAgent", trains=False,
                        settings=None),
}
AGENT_KINDS = tuple(AGENTS)


def agent_kind(name: str, what: str = "agent") -> AgentKind:
    """The registered kind ``name``, or a one-line error naming the known ones."""
    if name not in AGENTS:
        raise VlmAgentError(f"unknown {what} {name!r}; choose one of {', '.join(AGENTS)}")
    return AGENTS[name]


def kind_options(kind: str, given: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """The options of ``given`` (settings group -> options) that go with agent ``kind``:
    its own group's (:attr:`AgentKind.settings`), none for a kind that takes none."""
    group = agent_kind(kind).settings
    return dict(given.get(group) or {}) if group is not None else {}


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


def build_agent(
    recipe: str | Mapping[str, Any],
    env: str | None,
    env_options: dict[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    seed: int | None = None,
    *,
    weights: Path | None = None,
    origin: Path | None = None,
) -> Any:
    """The one factory of agents: a fresh run's, a resumed run's, a checkpoint's.

    ``recipe`` says what to build: an agent kind (:data:`AGENTS`), built for ``env`` with
    ``options`` (:func:`make_agent`); or an ``Agent.describe()`` dict (a checkpoint's
    ``vlmagent.json``, a run's ``config.json``), rebuilt as it was saved (its class's
    ``from_description``; a class without one goes through :func:`make_agent` with the
    env and, as options, the description's ``config`` dict if it has one, else its other
    keys). Either way ``seed`` first seeds every global RNG (python, numpy, torch) and then
    the agent's own initialisation (the VLM's heads), so the initial weights follow it: a
    run restarted from its description starts from the weights it first started from.
    ``seed=None`` leaves the global RNGs as they are (the VLM's heads take seed 0), for
    agents whose weights are loaded anyway.

    ``weights``: a checkpoint folder whose weights are loaded into the agent. ``origin``
    (default ``weights``) names the file or folder in error messages, which are one line.
    """
    if seed is not None:
        from vlmagent.seeding import seed_everything

        seed_everything(seed)
    head_seed = 0 if seed is None else seed
    if isinstance(recipe, str):
        agent = make_agent(recipe, env=env, env_options=env_options, seed=head_seed,
                           **dict(options or {}))
    else:
        agent = _from_description(dict(recipe), env, env_options, head_seed,
                                  origin if origin is not None else weights)
    if weights is not None:
        _load_weights(agent, Path(weights))
    return agent


def _from_description(description: dict[str, Any], env: str | None,
                      env_options: dict[str, Any] | None, seed: int, origin: Any) -> Any:
    """A new agent (initial weights) from ``Agent.describe()`` output (see
    :func:`build_agent`); its action names must be the description's."""
    kind = str(description["kind"])
    cls = agent_kind(kind, "agent kind").load_class()
    try:
        if hasattr(cls, "from_description"):
            agent = cls.from_description(description, seed=seed)
        else:
            # A description's "config" holds the agent's constructor options when it has
            # one (the VLM's VLMConfig); otherwise its other keys are the options.
            options = description.get("config")
            if not isinstance(options, dict):
                options = {
                    k: v for k, v in description.items() if k not in ("kind", "action_names")
                }
            agent = make_agent(kind, env=env, env_options=env_options, seed=seed, **options)
    except VlmAgentError:
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError) as exc:
        raise VlmAgentError(f"cannot rebuild the agent from {origin}: {first_line(exc)}") from None
    if list(agent.action_names) != list(description["action_names"]):
        raise VlmAgentError(
            f"{origin} was trained with actions {description['action_names']}, "
            f"the rebuilt agent has {agent.action_names}"
        )
    return agent


def _load_weights(agent: Any, directory: Path) -> None:
    from safetensors import SafetensorError

    try:
        agent.load_weights(directory)
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, SafetensorError) as exc:
        # SafetensorError: a truncated or damaged weight file.
        raise VlmAgentError(
            f"cannot rebuild the agent from {directory}: {first_line(exc)}"
        ) from None
