"""The environments vlmagent knows, by short name and as gymnasium ids.

Registered explicitly, MiniGrid style: ``frozenlake`` (``vlmagent/FrozenLake-v0``),
``fetch`` (``vlmagent/Fetch-v0``), ``gotoredballgrey`` (``vlmagent/GoToRedBallGrey-v0``).
Any other MiniGrid/BabyAI gymnasium id gets the same wrappers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from vlmagent.envs.config import EnvConfig, check_actions
from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS, RandomMapFrozenLake
from vlmagent.envs.wrappers import (
    FROZENLAKE,
    MACRO_ACTIONS,
    MINIGRID,
    NATIVE_MINIGRID_ACTIONS,
    MacroActions,
    NamedActions,
    RGBObservation,
    TextObservation,
    World,
)
from vlmagent.errors import VlmAgentError


@dataclass(frozen=True)
class EnvSpec:
    """A named environment."""

    name: str
    gym_id: str
    base_id: str | None
    """The MiniGrid/BabyAI id underneath, or None for FrozenLake."""
    summary: str
    world: World = MINIGRID
    """How its states are drawn and described."""


ENVS: dict[str, EnvSpec] = {
    "frozenlake": EnvSpec(
        "frozenlake",
        "vlmagent/FrozenLake-v0",
        None,
        "FrozenLake 8x8, not slippery, new random holes every reset, 100 steps",
        FROZENLAKE,
    ),
    "fetch": EnvSpec(
        "fetch",
        "vlmagent/Fetch-v0",
        "MiniGrid-Fetch-8x8-N3-v0",
        "MiniGrid-Fetch-8x8-N3-v0: pick up the object the mission names",
    ),
    "gotoredballgrey": EnvSpec(
        "gotoredballgrey",
        "vlmagent/GoToRedBallGrey-v0",
        "BabyAI-GoToRedBallGrey-v0",
        "BabyAI-GoToRedBallGrey-v0: go to the red ball among grey objects",
    ),
}


def env_names() -> list[str]:
    """Short names of the registered environments."""
    return list(ENVS)


def _minigrid_ids() -> set[str]:
    import minigrid  # noqa: F401  (registers MiniGrid-* and BabyAI-* ids)

    return {k for k in gym.registry if k.startswith(("MiniGrid-", "BabyAI-"))}


def resolve(name: str) -> tuple[str | None, str]:
    """(base MiniGrid id or None for FrozenLake, canonical name). Raises VlmAgentError."""
    key = name.strip()
    low = key.lower()
    if low in ENVS:
        return ENVS[low].base_id, low
    for spec in ENVS.values():
        if key == spec.gym_id:
            return spec.base_id, spec.name
    if key in _minigrid_ids():
        return key, key
    raise VlmAgentError(
        f"unknown env {name!r}; known: {', '.join(env_names())} "
        "(or any MiniGrid-*/BabyAI-* gymnasium id)"
    )


def action_names(name: str, actions: str = EnvConfig.actions, **_: Any) -> list[str]:
    """The English action names of env ``name`` with these options (no env is built)."""
    base_id, _canon = resolve(name)
    if base_id is None:
        return list(FROZENLAKE_ACTIONS)
    return (
        list(MACRO_ACTIONS) if check_actions(actions) == "macro" else list(NATIVE_MINIGRID_ACTIONS)
    )


def make_env(name: str, **options: Any) -> gym.Env:
    """Build env ``name`` with image+text observations.

    ``name``: a short name (``env_names()``), a ``vlmagent/...`` id, or a MiniGrid/BabyAI
    id. ``options``: the fields of :class:`~vlmagent.envs.config.EnvConfig` (``image_size``,
    ``fov``, ``actions``, ``size``, ``max_steps``), which also holds their defaults.
    """
    cfg = EnvConfig.from_options(options)
    base_id, canon = resolve(name)
    world = ENVS[canon].world if canon in ENVS else MINIGRID
    if base_id is None:
        if cfg.size < 2:
            raise VlmAgentError(f"FrozenLake size must be at least 2, not {cfg.size}")
        env: gym.Env = RandomMapFrozenLake(size=cfg.size)
        env = gym.wrappers.TimeLimit(env, max_episode_steps=cfg.max_steps or 100)
        env = NamedActions(env, FROZENLAKE_ACTIONS)
    else:
        _minigrid_ids()
        kwargs = {} if cfg.max_steps is None else {"max_steps": int(cfg.max_steps)}
        env = gym.make(base_id, **kwargs)
        if check_actions(cfg.actions) == "macro":
            env = MacroActions(env)
        else:
            env = NamedActions(env, NATIVE_MINIGRID_ACTIONS)
    env = RGBObservation(env, cfg.image_size, world=world)
    return TextObservation(env, fov=cfg.fov, world=world)


def make_vec_env(
    name: str, num_envs: int, seed: int | None = None, **options: Any
) -> gym.vector.SyncVectorEnv:
    """``num_envs`` copies of env ``name`` in a SyncVectorEnv (the first reset seeds them
    ``seed, seed+1, ...`` when the caller passes ``seed`` to ``reset``)."""
    if num_envs < 1:
        raise VlmAgentError(f"number of envs must be at least 1, not {num_envs}")
    make_env(name, **options).close()  # validate name and options once, eagerly
    return gym.vector.SyncVectorEnv([lambda: make_env(name, **options) for _ in range(num_envs)])


def _entry(name: str):
    def make(render_mode: str | None = None, **options: Any) -> gym.Env:
        if render_mode not in (None, "rgb_array"):
            raise VlmAgentError(f"render_mode must be 'rgb_array', not {render_mode!r}")
        return make_env(name, **options)

    return make


def register_envs() -> None:
    """Register the named envs with gymnasium (idempotent)."""
    for spec in ENVS.values():
        if spec.gym_id not in gym.registry:
            gym.register(id=spec.gym_id, entry_point=_entry(spec.name), disable_env_checker=True)
