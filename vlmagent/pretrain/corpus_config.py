"""What the pretraining corpus is made of and how it is mixed: the sample record, the
config, the task names and default weights, and the two choices both worlds make the same
way (which task a pose gets, and the value target of a state).

It sits below :mod:`vlmagent.pretrain.corpus` and the two worlds' scene builders
(:mod:`~vlmagent.pretrain.frozenlake_scenes`, :mod:`~vlmagent.pretrain.minigrid_scenes`)
so that they share one :class:`Sample` and one :class:`CorpusConfig` without importing
each other. Import them from :mod:`vlmagent.pretrain.corpus`; numpy only.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

TASK_NAMES = ("caption", "spatial", "action", "closer", "trap", "generate", "compare")
FROZENLAKE_SIZES = (4, 5, 6, 7, 9, 10)

#: Default mix of scene sources (normalised). About a quarter FrozenLake, a fifth GoTo
#: scenes (GoToRedBallGrey-like: one named object among distractors), more than half pickup
#: scenes (Fetch-like: pick the named object, not a distractor). The pickup share was a
#: third until v5 (2026-12-24): the comparison "is the object ahead the asked-for one"
#: needs many decisions before it is learnt at this size (docs/experiments.md).
DEFAULT_SOURCE_WEIGHTS: dict[str, float] = {
    "frozenlake-4x4": 0.04,
    "frozenlake-5x5": 0.05,
    "frozenlake-6x6": 0.06,
    "frozenlake-7x7": 0.08,
    "frozenlake-9x9": 0.08,
    "frozenlake-10x10": 0.05,
    "BabyAI-GoToLocal-v0": 0.08,
    "BabyAI-GoToLocalS8N7-v0": 0.05,
    "BabyAI-GoToLocalS6N4-v0": 0.03,
    "BabyAI-GoToObj-v0": 0.04,
    "BabyAI-GoToObjS4-v0": 0.02,
    "BabyAI-GoToObjS6-v1": 0.03,
    "MiniGrid-GoToObject-6x6-N2-v0": 0.02,
    "MiniGrid-GoToObject-8x8-N2-v0": 0.03,
    "MiniGrid-Empty-6x6-v0": 0.01,
    "MiniGrid-Empty-Random-6x6-v0": 0.01,
    "BabyAI-PickupDist-v0": 0.45,
    "BabyAI-PickupLoc-v0": 0.35,
}

#: (``compare`` is off: with it, a 10% share, and the value loss, the model of 2026-12-20 fit
#: cloned labels on held-out states far less, see the bundled model's card.)
DEFAULT_TASK_WEIGHTS: dict[str, float] = {
    "action": 0.6,
    "generate": 0.13,
    "caption": 0.06,
    "spatial": 0.08,
    "closer": 0.09,
    "compare": 0.0,
    "trap": 0.04,
}


@dataclass
class Sample:
    """One corpus example."""

    image: np.ndarray
    """uint8 (H, W, 3) frame of the scene."""
    prompt: str
    """The user text, WITHOUT an image placeholder (the model family inserts the image)."""
    answer: str
    """The assistant text."""
    task: str
    """One of :data:`TASK_NAMES`."""
    source: str
    """``frozenlake-NxN`` or the MiniGrid/BabyAI gymnasium id the scene came from."""
    size: int
    """Map side (FrozenLake) or grid width (MiniGrid)."""
    description: str
    """The state's full description (also when the prompt leaves it out)."""
    best_actions: tuple[str, ...] = ()
    """Every oracle-optimal action of the state (``action``/``closer``/``generate``; the
    answer names one)."""
    value: float | None = None
    """``action`` samples: the value target of the state (see :func:`value_target`)."""


@dataclass
class CorpusConfig:
    """How the corpus is mixed. Every field has a default that suits the bundled model."""

    source_weights: dict[str, float] = field(
        default_factory=lambda: dict(DEFAULT_SOURCE_WEIGHTS)
    )
    """Scene sources and their weights (``frozenlake-NxN`` or MiniGrid/BabyAI ids)."""
    task_weights: dict[str, float] = field(default_factory=lambda: dict(DEFAULT_TASK_WEIGHTS))
    """Task weights; tasks that do not apply to a state are dropped and the rest renormalised."""
    poses_per_scene: int = 3
    """Samples drawn from one map or env reset, each with its own agent pose and task."""
    max_premoves: int = 6
    """MiniGrid: up to this many random macros move the agent away from the reset pose."""
    facing_prob: float = 0.4
    """MiniGrid: chance that the agent is put right in front of an object (target or not)."""
    facing_target_prob: float = 0.4
    """MiniGrid: chance that the agent is put right in front of a target of its mission (the
    one state where "pick up" is right: rare on random poses, and the hardest to learn)."""
    paraphrase_prob: float = 0.75
    """Chance that a pickup mission's "pick up" is replaced by a verb of PICKUP_VERBS."""
    text_prob: float = 0.5
    """Chance that a spatial/closer/trap prompt includes the description."""
    frozenlake_fov: int = 1
    """Traps and walls within this Manhattan distance are described (the env's default)."""
    frozenlake_p: float = 0.8
    """Probability that a FrozenLake cell is frozen (the env's value)."""
    frozenlake_transform_prob: float = 0.25
    """Chance that a FrozenLake map is rotated/mirrored (so every move is sometimes best)."""
    trap_conclusions: bool = False
    """FrozenLake ``generate`` samples: each trap next to the agent is followed by the move it
    rules out ("A trap is 1 step to my south, so I don't move south."), so the answer
    that follows the reasoning is one step from it (bundled model v5 was taught without)."""
    minigrid_reasoning: str = "target_first"
    """How MiniGrid ``generate`` samples think (see
    :data:`vlmagent.pretrain.minigrid_scenes.REASONING_STYLES`): ``target_first`` (bundled
    model v5: where the asked-for object is, then an object ahead that is not it),
    ``ahead_first`` (the object ahead compared with the mission first, then where the
    asked-for one is), ``quoted`` (the asked-for object's line of the description quoted
    word for word: "I see a green key 5 steps ahead of me to the right.")."""
    value_gamma: float = 0.99
    """The discount of the value targets (PPO's default gamma)."""
    value_rho: float = 0.95
    """A further discount per step of the oracle's path in the value targets: the chance
    that a policy short of the oracle's keeps on course (the targets are then nearer to
    what a pretrained policy gets than the oracle's own return)."""


def pick_task(cfg: CorpusConfig, rng: np.random.Generator, applicable: Iterable[str]
              ) -> str | None:
    """A task for one pose: drawn from the ``applicable`` ones by ``cfg.task_weights``
    (renormalised over those with a positive weight), or None when none has one."""
    names = [t for t in applicable if cfg.task_weights.get(t, 0) > 0]
    if not names:
        return None
    w = np.array([cfg.task_weights[t] for t in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def value_target(cfg: CorpusConfig, distance: int, max_steps: int | None) -> float:
    """The value target of a state ``distance`` steps from success on the oracle's
    path (<= 0: none): ``(gamma * rho) ** (distance - 1)`` times the success reward,
    MiniGrid's ``1 - 0.9 * distance / max_steps`` (as if the episode started here) or
    FrozenLake's 1."""
    if distance <= 0:
        return 0.0
    reward = 1.0 if max_steps is None else max(0.0, 1.0 - 0.9 * distance / max_steps)
    return float((cfg.value_gamma * cfg.value_rho) ** (distance - 1) * reward)


def best_names(task: str, best: list[int], names: tuple[str, ...]) -> tuple[str, ...]:
    """:attr:`Sample.best_actions`: the names of the optimal actions ``best`` for the
    tasks whose answer is one of them, else empty."""
    return tuple(names[i] for i in best) if task in ("action", "closer", "generate") else ()
