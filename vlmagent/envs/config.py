"""The environment options every env accepts: one dataclass, the only place they live.

``make_env(name, **options)`` validates its options by building an :class:`EnvConfig`,
and the CLI's env options (``--image-size``, ``--fov``, ...) are generated from it
(:mod:`vlmagent.settings`). Light: no gymnasium.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from vlmagent.errors import VlmAgentError

#: Observation sides accepted (pixels): every VLM resizes to well under the maximum, and a
#: 5000-pixel frame made each env step take seconds.
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 8, 1024


@dataclass(frozen=True)
class EnvConfig:
    """Options of :func:`vlmagent.envs.make_env` (any env)."""

    image_size: int = 224
    """Side of the square RGB observation, in pixels."""
    fov: int = 1
    """FrozenLake: describe traps and walls within this Manhattan distance."""
    actions: str = "macro"
    """MiniGrid: the action set, ``macro`` (the paper's five) or ``native`` (MiniGrid's
    seven)."""
    size: int = 8
    """FrozenLake: side of the map."""
    max_steps: int | None = None
    """Episode step limit (default: 100 for FrozenLake, the env's own for MiniGrid)."""

    def __post_init__(self) -> None:
        if not MIN_IMAGE_SIZE <= self.image_size <= MAX_IMAGE_SIZE:
            raise VlmAgentError(
                f"image size must be {MIN_IMAGE_SIZE} to {MAX_IMAGE_SIZE} pixels, "
                f"not {self.image_size}"
            )
        if self.fov < 0:
            raise VlmAgentError(f"--fov must be 0 or more steps, not {self.fov}")
        if self.size < 2:
            raise VlmAgentError(f"--size must be at least 2, not {self.size}")
        if self.max_steps is not None and self.max_steps < 1:
            raise VlmAgentError(f"--max-steps must be at least 1, not {self.max_steps}")

    @classmethod
    def from_options(cls, options: dict[str, Any]) -> EnvConfig:
        """From ``make_env``-style keyword options; unknown ones are a one-line error."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - names)
        if unknown:
            raise VlmAgentError(
                f"unknown env options: {', '.join(unknown)}; known: {', '.join(sorted(names))}"
            )
        return cls(**options)

    def to_options(self) -> dict[str, Any]:
        """The options as ``make_env`` keywords (unset ones, None, left out)."""
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


def check_actions(actions: str) -> str:
    """``actions`` if it names an action set, else a one-line error."""
    if actions not in ("macro", "native"):
        raise VlmAgentError(f"--actions must be 'macro' or 'native', not {actions!r}")
    return actions
