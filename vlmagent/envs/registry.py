"""The environments vlmagent knows, by short name and as gymnasium ids.

Registered explicitly, MiniGrid style: ``frozenlake`` (``vlmagent/FrozenLake-v0``),
``fetch`` (``vlmagent/Fetch-v0``), ``gotoredballgrey`` (``vlmagent/GoToRedBallGrey-v0``).
Any other MiniGrid/BabyAI gymnasium id gets the same wrappers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym

from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS, RandomMapFrozenLake
from vlmagent.envs.wrappers import (
    MACRO_ACTIONS,
    NATIVE_MINIGRID_ACTIONS,
    MacroActions,
    NamedActions,
    RGBObservation,
    TextObservation,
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


ENVS: dict[str, EnvSpec] = {
    "frozenlake": EnvSpec(
        "frozenlake",
        "vlmagent/FrozenLake-v0",
        None,
        "FrozenLake 8x8, not slippery, new random holes every reset, 100 steps",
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

#: Options every env accepts (``make_env(name, **options)``).
ENV_OPTIONS = ("image_size", "fov", "actions", "size", "max_steps")


#: Observation sides accepted (pixels): every VLM resizes to well under the maximum, and a
#: 5000-pixel frame made each env step take seconds.
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 8, 1024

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


def action_names(name: str, actions: str = "macro", **_: Any) -> list[str]:
    """The English action names of env ``name`` with these options (no env is built)."""
    base_id, _canon = resolve(name)
    if base_id is None:
        return list(FROZENLAKE_ACTIONS)
    return (
        list(MACRO_ACTIONS) if _check_actions(actions) == "macro" else list(NATIVE_MINIGRID_ACTIONS)
    )


def _check_actions(actions: str) -> str:
    if actions not in ("macro", "native"):
        raise VlmAgentError(f"--actions must be 'macro' or 'native', not {actions!r}")
    return actions


def make_env(
    name: str,
    *,
    image_size: int = 224,
    fov: int = 1,
    actions: str = "macro",
    size: int = 8,
    max_steps: int | None = None,
) -> gym.Env:
    """Build env ``name`` with image+text observations.

    Args:
        name: a short name (``env_names()``), a ``vlmagent/...`` id, or a MiniGrid/BabyAI id.
        image_size: side of the square RGB observation, in pixels.
        fov: FrozenLake only: traps and walls within this Manhattan distance are described.
        actions: MiniGrid only: ``macro`` (the paper's five) or ``native`` (MiniGrid's seven).
        size: FrozenLake only: side of the map.
        max_steps: episode step limit; default 100 for FrozenLake, the env's own for MiniGrid.
    """
    if not MIN_IMAGE_SIZE <= image_size <= MAX_IMAGE_SIZE:
        raise VlmAgentError(
            f"image size must be {MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} pixels, not {image_size}"
        )
    base_id, _canon = resolve(name)
    if base_id is None:
        if size < 2:
            raise VlmAgentError(f"FrozenLake size must be at least 2, not {size}")
        env: gym.Env = RandomMapFrozenLake(size=size)
        env = gym.wrappers.TimeLimit(env, max_episode_steps=max_steps or 100)
        env = NamedActions(env, FROZENLAKE_ACTIONS)
    else:
        _minigrid_ids()
        kwargs = {} if max_steps is None else {"max_steps": int(max_steps)}
        env = gym.make(base_id, **kwargs)
        if _check_actions(actions) == "macro":
            env = MacroActions(env)
        else:
            env = NamedActions(env, NATIVE_MINIGRID_ACTIONS)
    env = RGBObservation(env, image_size)
    return TextObservation(env, fov=fov)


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
