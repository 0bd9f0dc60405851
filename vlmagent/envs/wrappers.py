"""Wrappers that turn FrozenLake and MiniGrid/BabyAI into image+text environments.

One transformation each, the observation/action space set in ``__init__``:

- :class:`MacroActions` - MiniGrid's native actions become the paper's five macros,
  each counted as ONE step for ``max_steps`` and for the success reward.
- :class:`NamedActions` - exposes ``action_names`` for envs that keep their own actions.
- :class:`RGBObservation` - the observation becomes ``{"image": full-grid RGB frame}``.
- :class:`TextObservation` - adds ``"text"``, the rule-based description of the state.

How a state is drawn and described depends on the game underneath: a :class:`World`
(:data:`FROZENLAKE`, :data:`MINIGRID`) carries both, and the env spec says which one an
env uses (dispatch on data, not on attributes of the base env).
"""

from __future__ import annotations

import contextlib
import io
import string
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from vlmagent.envs.describe import describe_frozenlake, describe_minigrid_env
from vlmagent.envs.render import FrozenLakeRenderer, MiniGridRenderer


@dataclass(frozen=True)
class World:
    """How the states of one game are drawn and described."""

    name: str
    renderer: Callable[[int], Callable[[Any], np.ndarray]]
    """``renderer(size)(base_env)``: the full-grid RGB frame, ``size`` x ``size``."""
    describe: Callable[[Any, str, Sequence[str], int], str]
    """``describe(base_env, last_action, action_names, fov)``: the English description."""
    state_key: Callable[[Any], bytes]
    """``state_key(base_env)``: bytes equal exactly when the env is in the same state
    (what the agent could see, not how it got there: FrozenLake's "I took action ..."
    line and the step count are not in it). GiGPO's step groups are made of these."""


def _frozenlake_renderer(size: int) -> Callable[[Any], np.ndarray]:
    renderer = FrozenLakeRenderer(size)
    return lambda base: renderer.render(base.desc, base.s)


def _describe_frozenlake(base: Any, last: str, names: Sequence[str], fov: int) -> str:
    row, col = divmod(int(base.s), base.desc.shape[1])
    return describe_frozenlake(base.desc, row, col, last, fov)


def _frozenlake_state(base: Any) -> bytes:
    return np.asarray(base.desc).tobytes() + int(base.s).to_bytes(4, "little")


def _minigrid_state(base: Any) -> bytes:
    carrying = base.carrying.encode() if base.carrying is not None else (0, 0, 0)
    head = [int(v) for v in (*base.agent_pos, base.agent_dir, *carrying)]
    return base.grid.encode().tobytes() + np.asarray(head, dtype=np.int16).tobytes()


def _minigrid_renderer(size: int) -> Callable[[Any], np.ndarray]:
    return MiniGridRenderer(size).render


FROZENLAKE = World("frozenlake", _frozenlake_renderer, _describe_frozenlake, _frozenlake_state)
MINIGRID = World(
    "minigrid",
    _minigrid_renderer,
    lambda base, last, names, fov: describe_minigrid_env(base, names),
    _minigrid_state,
)


MACRO_ACTIONS: dict[str, tuple[int, ...]] = {
    # MiniGrid native: 0 left, 1 right, 2 forward, 3 pickup, 4 drop, 5 toggle, 6 done.
    "move forward": (2,),
    "pick up": (3,),
    "move left": (0, 2),
    "move right": (1, 2),
    "move back": (0, 0, 2),
}
NATIVE_MINIGRID_ACTIONS = (
    "turn left",
    "turn right",
    "move forward",
    "pick up",
    "drop",
    "toggle",
    "done",
)

#: Every character a description can contain.
TEXT_CHARSET = frozenset(string.ascii_letters + string.digits + " .,:;-'!?()\n")
TEXT_MAX_LENGTH = 16384


def text_space() -> spaces.Text:
    return spaces.Text(max_length=TEXT_MAX_LENGTH, min_length=0, charset=TEXT_CHARSET)


def quiet_reset(env: gym.Env, **kwargs: Any) -> Any:
    """Reset with stdout swallowed: BabyAI prints 'Sampling rejected: ...' while generating."""
    with contextlib.redirect_stdout(io.StringIO()):
        return env.reset(**kwargs)


class NamedActions(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Attach English names to an env's own discrete actions."""

    def __init__(self, env: gym.Env, action_names: Sequence[str]) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, action_names=list(action_names))
        super().__init__(env)
        assert isinstance(env.action_space, spaces.Discrete)
        assert env.action_space.n == len(action_names)
        self.action_names = list(action_names)

    def reset(self, **kwargs: Any) -> Any:
        return quiet_reset(self.env, **kwargs)


class MacroActions(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """The paper's MiniGrid macros; a macro is ONE step.

    Each sub-step sees the step counter as it was before the macro, so MiniGrid's
    ``step_count`` grows by one per macro: the success reward ``1 - 0.9 t/T`` and the
    ``max_steps`` truncation both count macros. A macro stops at the first sub-step that
    terminates the episode (a success reached mid-macro is kept); truncation is read from
    the last sub-step taken, so the final macro of an episode still runs to completion.
    """

    def __init__(self, env: gym.Env, macros: dict[str, tuple[int, ...]] | None = None) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, macros=macros)
        super().__init__(env)
        self.macros = dict(macros or MACRO_ACTIONS)
        self.action_names = list(self.macros)
        self._plans = list(self.macros.values())
        self.action_space = spaces.Discrete(len(self._plans))

    def reset(self, **kwargs: Any) -> Any:
        return quiet_reset(self.env, **kwargs)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        base = self.env.unwrapped
        start = base.step_count
        total = 0.0
        for sub in self._plans[int(action)]:
            base.step_count = start
            obs, reward, terminated, truncated, info = self.env.step(sub)
            total += float(reward)
            if terminated:
                break
        base.step_count = start + 1
        return obs, total, terminated, truncated, info


class RGBObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Replace the observation by ``{"image": full-grid RGB frame}``, ``size`` x ``size``,
    drawn as ``world`` draws its states."""

    def __init__(self, env: gym.Env, size: int = 224, world: World = MINIGRID) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, size=size, world=world)
        super().__init__(env)
        self.image_size = int(size)
        # The only render mode is our own fast frame; the base env's pygame modes are hidden.
        self.metadata = {**env.metadata, "render_modes": ["rgb_array"]}
        self.observation_space = spaces.Dict(
            {"image": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8)}
        )
        self.world = world
        self._render = world.renderer(self.image_size)

    def frame(self) -> np.ndarray:
        return self._render(self.env.unwrapped)

    @property
    def render_mode(self) -> str:
        return "rgb_array"

    def render(self) -> np.ndarray:
        """The current frame (the same image the observation carries)."""
        return self.frame()

    def observation(self, observation: Any) -> dict[str, Any]:
        return {"image": self.frame()}


def minigrid_frame(base: Any, size: int) -> np.ndarray:
    """Full-grid RGB frame of a MiniGridEnv, ``size`` x ``size``, without the view highlight,
    by MiniGrid's own ``Grid.render`` (the reference :class:`MiniGridRenderer` matches)."""
    n = max(base.width, base.height)
    tile = -(-size // n)  # ceil: render at least as large, then shrink if needed
    img = base.grid.render(tile, base.agent_pos, base.agent_dir, highlight_mask=None)
    if img.shape[0] != size or img.shape[1] != size:
        from PIL import Image

        img = np.asarray(Image.fromarray(img).resize((size, size), Image.BILINEAR))
    return img


class TextObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Add ``"text"``: the English description of the state (see :mod:`vlmagent.envs.describe`).

    Tracks the last action's name, which the FrozenLake description starts with.
    ``world`` says how the game's states are described.
    """

    def __init__(self, env: gym.Env, fov: int = 1, world: World = MINIGRID) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, fov=fov, world=world)
        super().__init__(env)
        assert isinstance(env.observation_space, spaces.Dict)
        self.fov = int(fov)
        self.observation_space = spaces.Dict({**env.observation_space.spaces, "text": text_space()})
        self._names = list(env.get_wrapper_attr("action_names"))
        self.world = world
        self._last = "noop"

    def describe(self) -> str:
        return self.world.describe(self.env.unwrapped, self._last, self._names, self.fov)

    def state_key(self) -> bytes:
        """The env's state as bytes (:attr:`World.state_key`)."""
        return self.world.state_key(self.env.unwrapped)

    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last = "noop"
        return {**obs, "text": self.describe()}, info

    def step(self, action: Any) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last = self._names[int(action)]
        return {**obs, "text": self.describe()}, reward, terminated, truncated, info
