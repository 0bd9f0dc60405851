"""Synthetic image+text pretraining corpus for the bundled model, from NON-benchmark scenes.

Every sample is one gridworld scene (an RGB frame from vlmagent's own renderers and the
rule-based description the envs give) with a question and its answer. Tasks:

- ``caption``: "Describe what you see." -> the visible part of the description (the
  ``I see:`` list and what the agent carries; not the last action or the mission, which
  the image cannot show).
- ``spatial``: "Where is the red key?" -> "The red key is 3 steps ahead of me to the left.",
  "What is 1 step ahead of me?", "Is there a trap 1 step to my east?" (yes/no); answers
  are read off the description's lines, so they always agree with it.
- ``action``: the paper's state prompt, EXACTLY as the agent will see it
  (:data:`vlmagent.prompts.DEFAULT_STATE_TEMPLATE` around the description) -> the paper's
  action prompt (:data:`~vlmagent.prompts.DEFAULT_ACTION_TEMPLATE`) with an optimal action
  from :mod:`vlmagent.pretrain.oracle`, ties broken by the corpus RNG.
- ``closer``: "Which move brings me closer to the goal?" -> an optimal move (skipped when
  the right action is to pick up or the agent already faces the target).
- ``trap`` (FrozenLake): "Which moves lead into a trap?" -> their names, or "none".
- ``generate``: the generating policy's prompt, EXACTLY as the agent writes it (the state
  prompt, then :data:`vlmagent.answers.DEFAULT_INSTRUCTION` naming the env's actions) ->
  ``<think>`` a short reasoning the description makes true (where the goal or the
  nearest asked-for object is, the traps next to the agent, the object ahead that the
  mission does not ask for) ``</think><answer>`` an optimal action ``</answer>``.
- ``compare`` (MiniGrid, an object 1 step ahead): "Is the object ahead of me the one my
  mission asks for?" -> "Yes, ..." / "No, ... is not ..." (the mission's object and the
  one in front, compared by color and type).

``action`` samples also carry a value target (:attr:`Sample.value`): the discounted return
the state is worth on the oracle's shortest path, discounted once more per step for a
policy that is not the oracle (:class:`CorpusConfig`'s ``value_gamma`` and
``value_rho``), so the pretrained value head ranks states by how far success is.

Spatial/closer/trap prompts carry the description with probability ``text_prob``; without
it the answer must come from the image.

Where the scenes come from (the point of the corpus is TRANSFER): FrozenLake maps of
sizes 4, 5, 6, 7, 9 and 10 (random maps as the env draws them, optionally rotated or
mirrored so the goal is not always south-east, the agent on a random cell from which the
goal can be reached, a random last-action name), and MiniGrid/BabyAI tasks that are
not benchmarks (BabyAI GoToObj/GoToLocal/PickupDist/PickupLoc variants, MiniGrid
GoToObject and Empty), reset with seeds from the corpus RNG and the agent moved by a few
random macros or put in front of an object. Never used: any MiniGrid-Fetch-*, any
GoToRedBall* (GoToRedBall, GoToRedBallGrey, GoToRedBallNoDists) and any 8x8 FrozenLake
map (:func:`forbidden_reason` enforces it). Every sample records its source and size.

Pickup missions are also paraphrased with a fixed list of English verbs for "pick up"
(:data:`PICKUP_VERBS`: "get a", "go get a", "fetch a", "go fetch a", "you must fetch a",
"grab a", ...). That list overlaps Fetch's mission phrasings on purpose: it is general
English knowledge (a web-pretrained VLM knows these verbs mean the same), taught on
BabyAI pickup scenes; no Fetch scene, layout or mission generator is involved.

MiniGrid poses are set directly on the env (``agent_pos``/``agent_dir``) after moves
simulated by the oracle, instead of stepping the env, so a random walk can never end an
episode (BabyAI would report a GoTo success) and stepping costs nothing. Missions with
a location ("the box behind you", PickupLoc) keep the reset pose, which they refer to.

Numpy only (no torch): the pretraining script imports this before it builds the model.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlmagent.answers import ANSWER_CLOSE, ANSWER_OPEN, THINK_CLOSE, THINK_OPEN, instruction
from vlmagent.envs.describe import describe_frozenlake, describe_minigrid
from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS
from vlmagent.envs.render import FrozenLakeRenderer
from vlmagent.envs.wrappers import minigrid_frame, quiet_reset
from vlmagent.errors import VlmAgentError
from vlmagent.pretrain.oracle import (
    FREE,
    MACRO_NAMES,
    MOVE_MACROS,
    PICKUP,
    cell_kinds,
    env_task,
    front_pos,
    frozenlake_best_actions,
    frozenlake_distances,
    frozenlake_trap_moves,
    minigrid_best_actions,
    minigrid_distance,
    simulate_macro,
)
from vlmagent.prompts import DEFAULT_ACTION_TEMPLATE, DEFAULT_STATE_TEMPLATE

TASK_NAMES = ("caption", "spatial", "action", "closer", "trap", "generate", "compare")
FROZENLAKE_SIZES = (4, 5, 6, 7, 9, 10)

#: Default mix of scene sources (normalised). About a third FrozenLake, a third GoTo
#: scenes (GoToRedBallGrey-like: one named object among distractors), a third pickup
#: scenes (Fetch-like: pick the named object, not a distractor).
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
    "BabyAI-PickupDist-v0": 0.18,
    "BabyAI-PickupLoc-v0": 0.14,
}

DEFAULT_TASK_WEIGHTS: dict[str, float] = {
    "action": 0.45,
    "generate": 0.15,
    "caption": 0.07,
    "spatial": 0.12,
    "closer": 0.07,
    "compare": 0.1,
    "trap": 0.04,
}

#: English verbs for "pick up" used to paraphrase pickup missions (see the module docstring).
PICKUP_VERBS = (
    "pick up",
    "get",
    "go get",
    "fetch",
    "go fetch",
    "you must fetch",
    "grab",
    "take",
    "bring me",
)

CAPTION_PROMPTS = ("Describe what you see.", "What do you see?", "Describe the scene.")
_COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
_TYPES = ("key", "ball", "box")
_COMPASS = ("north", "west", "east", "south")
_EGO = ("ahead of me", "behind me", "to my left", "to my right")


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
    """``action`` samples: the value target of the state (see the module docstring)."""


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
    facing_prob: float = 0.3
    """MiniGrid: chance that the agent is put right in front of an object (target or not)."""
    facing_target_prob: float = 0.15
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
    value_gamma: float = 0.99
    """The discount of the value targets (PPO's default gamma)."""
    value_rho: float = 0.95
    """A further discount per step of the oracle's path in the value targets: the chance
    that a policy short of the oracle's keeps on course (the targets are then nearer to
    what a pretrained policy gets than the oracle's own return)."""


def forbidden_reason(source: str, size: int | None = None) -> str | None:
    """Why ``source`` (of map size ``size``) may not be in the corpus, or None if allowed.

    Benchmark envs and all their variants are out: the bundled model's zero-shot skill
    must come from transfer.
    """
    low = source.lower()
    if "fetch" in low:
        return f"{source}: Fetch variants are benchmark envs"
    if "gotoredball" in low:
        return f"{source}: GoToRedBall* variants are benchmark envs"
    if low in ("frozenlake", "vlmagent/frozenlake-v0"):
        return f"{source}: the FrozenLake benchmark (8x8)"
    if low.startswith("frozenlake"):
        n = _frozenlake_size(source) if size is None else size
        if n == 8:
            return f"{source}: 8x8 FrozenLake maps are the benchmark"
    return None


def _frozenlake_size(source: str) -> int | None:
    m = re.fullmatch(r"frozenlake-(\d+)x(\d+)", source)
    if not m or m.group(1) != m.group(2):
        return None
    return int(m.group(1))


def _check_config(cfg: CorpusConfig, image_size: int) -> None:
    if image_size < 8:
        raise VlmAgentError(f"image size must be at least 8 pixels, not {image_size}")
    if not cfg.source_weights or min(cfg.source_weights.values()) < 0 or sum(
        cfg.source_weights.values()
    ) <= 0:
        raise VlmAgentError("source weights must be non-negative and not all zero")
    for src in cfg.source_weights:
        if (why := forbidden_reason(src)) is not None:
            raise VlmAgentError(f"forbidden corpus source: {why}")
        if src.lower().startswith("frozenlake"):
            n = _frozenlake_size(src)
            if n is None or n < 3:
                raise VlmAgentError(f"bad FrozenLake source {src!r}; write frozenlake-NxN, N >= 3")
        elif src not in _minigrid_ids():
            raise VlmAgentError(f"unknown corpus source {src!r}: not a MiniGrid/BabyAI id")
    unknown = set(cfg.task_weights) - set(TASK_NAMES)
    if unknown:
        raise VlmAgentError(f"unknown corpus tasks {sorted(unknown)}; known: {TASK_NAMES}")
    if min(cfg.task_weights.values(), default=0) < 0 or sum(cfg.task_weights.values()) <= 0:
        raise VlmAgentError("task weights must be non-negative and not all zero")
    if min(cfg.facing_prob, cfg.facing_target_prob) < 0 or (
        cfg.facing_prob + cfg.facing_target_prob > 1
    ):
        raise VlmAgentError("facing probabilities must be non-negative and sum to at most 1")
    if cfg.poses_per_scene < 1:
        raise VlmAgentError(f"poses per scene must be at least 1, not {cfg.poses_per_scene}")


def _minigrid_ids() -> set[str]:
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid-* and BabyAI-* ids)

    return {k for k in gym.registry if k.startswith(("MiniGrid-", "BabyAI-"))}


# ---------------------------------------------------------------------------- text helpers

_SEE_LINE = re.compile(r"^- (?P<thing>[^\d]+?) (?P<where>\d+ steps? .+|right under me)$")


def seen_things(description: str) -> list[tuple[str, str]]:
    """(thing, where) of each ``- <thing> <where>`` line: ("a red key", "1 step ahead of me")."""
    out = []
    for line in description.splitlines():
        m = _SEE_LINE.match(line)
        if m:
            out.append((m.group("thing"), m.group("where")))
    return out


def _definite(thing: str) -> str:
    """``a red key`` -> ``the red key`` (``the goal``, ``lava`` unchanged)."""
    for art in ("a ", "an "):
        if thing.startswith(art):
            return "the " + thing[len(art) :]
    return thing


def _cap(text: str) -> str:
    return text[:1].upper() + text[1:]


def _visible_part(description: str) -> str:
    """The description minus what the image cannot show (last action, actions, mission)."""
    drop = ("I took action ", "Possible game actions are: ", "My mission is: ")
    return "\n".join(line for line in description.splitlines() if not line.startswith(drop))


def paraphrase_pickup(mission: str, rng: np.random.Generator) -> str:
    """``pick up the red ball`` -> e.g. ``go fetch a red ball`` (a verb from PICKUP_VERBS)."""
    m = re.match(r"^pick up (a|an|the) (.+)$", mission)
    if not m:
        return mission
    verb = PICKUP_VERBS[int(rng.integers(len(PICKUP_VERBS)))]
    # "a" is right for a unique object too (Fetch-style); "the" only when BabyAI chose it.
    article = m.group(1) if rng.random() < 0.5 else "a"
    return f"{verb} {article} {m.group(2)}"


def action_answer(action: str) -> str:
    """The assistant text of an ``action`` sample."""
    return DEFAULT_ACTION_TEMPLATE.format(action)


def parse_action_answer(answer: str) -> str | None:
    """The action inside an ``action`` answer, or None if it is not one."""
    before, after = DEFAULT_ACTION_TEMPLATE.split("{}")
    if answer.startswith(before) and answer.endswith(after):
        return answer[len(before) : len(answer) - len(after)]
    return None


def generation_prompt(description: str, actions: Iterable[str]) -> str:
    """The user text of a ``generate`` sample: what the generating policy's prompt holds
    (:meth:`vlmagent.prompts.PromptBuilder.generation_prompt`, default templates)."""
    return f"{DEFAULT_STATE_TEMPLATE.format(description)} {instruction(list(actions))}"


def generation_answer(reasoning: str, action: str) -> str:
    """``<think>reasoning</think><answer>action</answer>``."""
    return f"{THINK_OPEN}{reasoning}{THINK_CLOSE}{ANSWER_OPEN}{action}{ANSWER_CLOSE}"


_AHEAD = "1 step ahead of me"


def _object_ahead(description: str) -> str | None:
    """The key, ball or box 1 step ahead of the agent (``a blue key``), if any."""
    return next((t for t, w in seen_things(description)
                 if w == _AHEAD and t.split()[-1] in _TYPES), None)


def _matches(thing: str, target_phrase: str) -> bool:
    """Whether the description's ``thing`` (``a red ball``) fits the mission's phrase
    (``the red ball``, ``a ball``, ``the red object``)."""
    want = [w for w in target_phrase.split() if w not in ("a", "an", "the", "object")]
    return all(w in thing.split() for w in want)


def _target_reasoning(description: str, target_phrase: str | None, ahead_is_target: bool
                      ) -> str:
    """What a ``generate`` sample thinks on MiniGrid: where the nearest object the mission
    asks for is (or that none is in sight), and an object ahead that is not it."""
    if not target_phrase:
        return "I look for my goal."
    things = seen_things(description)
    wanted = _definite(target_phrase)
    near = next(((t, w) for t, w in things if _matches(t, target_phrase)), None)
    said = (f"{_cap(_definite(near[0]))} is {near[1]}." if near is not None
            else f"I don't see {wanted}.")
    ahead = _object_ahead(description)
    if ahead is not None and not ahead_is_target:
        said += f" {_cap(ahead)} is {_AHEAD}, not {wanted}."
    return said


def _compare_answer(description: str, target_phrase: str | None, ahead_is_target: bool
                    ) -> str:
    """The answer of a ``compare`` sample (an object is 1 step ahead)."""
    ahead = _object_ahead(description) or "nothing"
    wanted = _definite(target_phrase or "my goal")
    if ahead_is_target:
        return f"Yes, {_definite(ahead)} is {_AHEAD}."
    return f"No, {ahead} is {_AHEAD}, not {wanted}."


def _yes_no(thing: str, where: str, yes: bool) -> str:
    return f"Yes, there is a {thing} {where}." if yes else f"No, there is no {thing} {where}."


def _with_text(description: str, question: str, rng: np.random.Generator, p: float) -> str:
    return f"{description}\n{question}" if rng.random() < p else question


# ---------------------------------------------------------------------------- generator


class _Generator:
    """Turns (source, RNG) into samples; caches envs and the FrozenLake renderer."""

    def __init__(self, cfg: CorpusConfig, image_size: int) -> None:
        self.cfg = cfg
        self.image_size = image_size
        self.renderer = FrozenLakeRenderer(image_size)
        self.envs: dict[str, Any] = {}

    # ------------------------------------------------------------ task choice
    def _pick_task(self, rng: np.random.Generator, applicable: Iterable[str]) -> str | None:
        names = [t for t in applicable if self.cfg.task_weights.get(t, 0) > 0]
        if not names:
            return None
        w = np.array([self.cfg.task_weights[t] for t in names], dtype=np.float64)
        return names[int(rng.choice(len(names), p=w / w.sum()))]

    # ------------------------------------------------------------ FrozenLake
    def frozenlake_scene(self, source: str, rng: np.random.Generator) -> Iterator[Sample]:
        from gymnasium.envs.toy_text.frozen_lake import generate_random_map

        cfg = self.cfg
        n = _frozenlake_size(source)
        assert n is not None and n != 8
        rows = generate_random_map(n, cfg.frozenlake_p, seed=int(rng.integers(2**31 - 1)))
        if rng.random() < cfg.frozenlake_transform_prob:
            rows = _dihedral(rows, int(rng.integers(1, 8)))
        desc = np.asarray(rows, dtype="c")  # (n, n) bytes, as gymnasium stores it
        dist = frozenlake_distances(rows)
        cells = np.argwhere(dist > 0)  # frozen cells from which the goal can be reached
        for _ in range(cfg.poses_per_scene):
            row, col = (int(v) for v in cells[int(rng.integers(len(cells)))])
            last = ("noop", *FROZENLAKE_ACTIONS)[int(rng.integers(len(FROZENLAKE_ACTIONS) + 1))]
            description = describe_frozenlake(desc, row, col, last, cfg.frozenlake_fov)
            best = frozenlake_best_actions(rows, row, col, dist)
            traps = frozenlake_trap_moves(rows, row, col)
            task = self._pick_task(
                rng, ("caption", "spatial", "action", "closer", "trap", "generate"))
            if task is None:
                continue
            prompt, answer = self._frozenlake_qa(task, description, best, traps, rng)
            yield Sample(
                image=self.renderer.render(desc, row * n + col),
                prompt=prompt,
                answer=answer,
                task=task,
                source=source,
                size=n,
                description=description,
                best_actions=_best_names(task, best, FROZENLAKE_ACTIONS),
                value=(self._value(int(dist[row, col]), None) if task == "action" else None),
            )

    def _frozenlake_qa(
        self,
        task: str,
        description: str,
        best: list[int],
        traps: list[int],
        rng: np.random.Generator,
    ) -> tuple[str, str]:
        p = self.cfg.text_prob
        if task == "action":
            action = FROZENLAKE_ACTIONS[best[int(rng.integers(len(best)))]]
            return DEFAULT_STATE_TEMPLATE.format(description), action_answer(action)
        if task == "generate":
            action = FROZENLAKE_ACTIONS[best[int(rng.integers(len(best)))]]
            things = seen_things(description)
            said = [f"The goal is {w}." for t, w in things if t == "the goal"]
            said += [f"A trap is {w}." for t, w in things if t == "a trap"]
            return (generation_prompt(description, FROZENLAKE_ACTIONS),
                    generation_answer(" ".join(said), action))
        if task == "closer":
            action = FROZENLAKE_ACTIONS[best[int(rng.integers(len(best)))]]
            q = "Which move brings me closer to the goal?"
            return _with_text(description, q, rng, p), _cap(action) + "."
        if task == "trap":
            q = "Which moves lead into a trap?"
            names = ", ".join(FROZENLAKE_ACTIONS[a] for a in traps) or "none"
            return _with_text(description, q, rng, p), names
        if task == "caption":
            return CAPTION_PROMPTS[int(rng.integers(len(CAPTION_PROMPTS)))], _visible_part(
                description
            )
        things = seen_things(description)
        kinds = ["goal"] + (["trap", "wall", "what"] if self.cfg.frozenlake_fov >= 1 else [])
        kind = kinds[int(rng.integers(len(kinds)))]
        if kind == "goal":
            where = next(w for t, w in things if t == "the goal")
            q, a = "Where is the goal?", f"The goal is {where}."
        else:
            d = _COMPASS[int(rng.integers(4))]
            here = [t for t, w in things if w == f"1 step to my {d}"]
            if kind == "what":
                q = f"What is 1 step to my {d}?"
                a = _cap(here[0]) + "." if here else "Nothing."
            else:
                q = f"Is there a {kind} 1 step to my {d}?"
                a = _yes_no(kind, f"1 step to my {d}", f"a {kind}" in here)
        return _with_text(description, q, rng, p), a

    # ------------------------------------------------------------ MiniGrid
    def _env(self, source: str) -> Any:
        if source not in self.envs:
            import gymnasium as gym

            self.envs[source] = gym.make(source).unwrapped
        return self.envs[source]

    def minigrid_scene(self, source: str, rng: np.random.Generator) -> Iterator[Sample]:
        cfg = self.cfg
        env = self._env(source)
        quiet_reset(env, seed=int(rng.integers(2**31 - 1)))
        try:
            task, targets = env_task(env)
        except ValueError as err:
            raise VlmAgentError(f"corpus source {source}: {err}") from err
        kinds = cell_kinds(env.grid)
        start = (int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir))
        instrs = getattr(env, "instrs", None)
        located = instrs is not None and getattr(instrs.desc, "loc", None) is not None
        facing = _facing_poses(env.grid, kinds)
        target_cells = set(targets)
        facing_target = [p for p in facing if front_pos(*p) in target_cells]
        mission = env.mission
        m = re.match(r"^(?:go to|pick up|get to) (.+)$", mission)
        target_phrase = m.group(1) if m else None
        for _ in range(cfg.poses_per_scene):
            x, y, d = self._pose(kinds, start, facing, facing_target, located, rng)
            env.agent_pos, env.agent_dir = (x, y), d
            said = mission
            if task == "pickup" and rng.random() < cfg.paraphrase_prob:
                said = paraphrase_pickup(mission, rng)
            description = describe_minigrid(
                env.grid, (x, y), d, env.carrying, said, MACRO_NAMES
            )
            best = minigrid_best_actions(kinds, (x, y), d, targets, task)
            ahead = _object_ahead(description)
            applicable = ["caption", "spatial"]
            if best:
                applicable += ["action", "generate"]
                if PICKUP not in best and target_phrase:
                    applicable.append("closer")
            if ahead is not None and target_phrase:
                applicable.append("compare")
            task_name = self._pick_task(rng, applicable)
            if task_name is None:
                continue
            prompt, answer = self._minigrid_qa(
                task_name, description, best, target_phrase, rng,
                ahead_is_target=front_pos(x, y, d) in target_cells)
            value = None
            if task_name == "action":
                value = self._value(minigrid_distance(kinds, (x, y), d, targets, task),
                                    int(env.max_steps))
            yield Sample(
                image=np.ascontiguousarray(minigrid_frame(env, self.image_size)),
                prompt=prompt,
                answer=answer,
                task=task_name,
                source=source,
                size=int(env.width),
                description=description,
                best_actions=_best_names(task_name, best, MACRO_NAMES),
                value=value,
            )
        env.agent_pos, env.agent_dir = start[:2], start[2]

    def _pose(
        self,
        kinds: np.ndarray,
        start: tuple[int, int, int],
        facing: list[tuple[int, int, int]],
        facing_target: list[tuple[int, int, int]],
        located: bool,
        rng: np.random.Generator,
    ) -> tuple[int, int, int]:
        if located:
            return start
        r = rng.random()
        if facing_target and r < self.cfg.facing_target_prob:
            return facing_target[int(rng.integers(len(facing_target)))]
        if facing and r < self.cfg.facing_target_prob + self.cfg.facing_prob:
            return facing[int(rng.integers(len(facing)))]
        state = start
        for _ in range(int(rng.integers(self.cfg.max_premoves + 1))):
            macro = MOVE_MACROS[int(rng.integers(len(MOVE_MACROS)))]
            outcome, nxt = simulate_macro(kinds, state, macro)
            if outcome == "moved":
                state = nxt
        return state

    def _value(self, distance: int, max_steps: int | None) -> float:
        """The value target of a state ``distance`` steps from success on the oracle's
        path (<= 0: none): ``(gamma * rho) ** (distance - 1)`` times the success reward,
        MiniGrid's ``1 - 0.9 * distance / max_steps`` (as if the episode started here) or
        FrozenLake's 1."""
        if distance <= 0:
            return 0.0
        reward = 1.0 if max_steps is None else max(0.0, 1.0 - 0.9 * distance / max_steps)
        return float((self.cfg.value_gamma * self.cfg.value_rho) ** (distance - 1) * reward)

    def _minigrid_qa(
        self,
        task: str,
        description: str,
        best: list[int],
        target_phrase: str | None,
        rng: np.random.Generator,
        ahead_is_target: bool = False,
    ) -> tuple[str, str]:
        p = self.cfg.text_prob
        if task == "action":
            action = MACRO_NAMES[best[int(rng.integers(len(best)))]]
            return DEFAULT_STATE_TEMPLATE.format(description), action_answer(action)
        if task == "generate":
            action = MACRO_NAMES[best[int(rng.integers(len(best)))]]
            reasoning = _target_reasoning(description, target_phrase, ahead_is_target)
            return (generation_prompt(description, MACRO_NAMES),
                    generation_answer(reasoning, action))
        if task == "compare":
            q = "Is the object ahead of me the one my mission asks for?"
            return f"{description}\n{q}", _compare_answer(description, target_phrase,
                                                          ahead_is_target)
        if task == "closer":
            action = MACRO_NAMES[best[int(rng.integers(len(best)))]]
            q = f"Which move brings me closer to {target_phrase}?"
            return _with_text(description, q, rng, p), _cap(action) + "."
        if task == "caption":
            return CAPTION_PROMPTS[int(rng.integers(len(CAPTION_PROMPTS)))], _visible_part(
                description
            )
        things = seen_things(description)
        objects = Counter(t for t, _ in things if " wall" not in t)
        unique = [t for t, c in objects.items() if c == 1]
        r = rng.random()
        if unique and r < 0.45:
            thing = unique[int(rng.integers(len(unique)))]
            where = next(w for t, w in things if t == thing)
            q, a = f"Where is {_definite(thing)}?", f"{_cap(_definite(thing))} is {where}."
        elif r < 0.6:
            absent = [
                f"a {c} {t}" for c in _COLORS for t in _TYPES if f"a {c} {t}" not in objects
            ]
            thing = absent[int(rng.integers(len(absent)))]
            q, a = f"Where is {_definite(thing)}?", f"I don't see {thing}."
        elif r < 0.85:
            here = [t for t, w in things if w == "1 step ahead of me"]
            q = "What is 1 step ahead of me?"
            a = _cap(here[0]) + "." if here else "Nothing."
        else:
            side = _EGO[int(rng.integers(len(_EGO)))]
            yes = any(" wall" in t and w == f"1 step {side}" for t, w in things)
            q, a = f"Is there a wall 1 step {side}?", _yes_no("wall", f"1 step {side}", yes)
        return _with_text(description, q, rng, p), a


def _best_names(task: str, best: list[int], names: tuple[str, ...]) -> tuple[str, ...]:
    return tuple(names[i] for i in best) if task in ("action", "closer", "generate") else ()


def _dihedral(rows: list[str], k: int) -> list[str]:
    """Transform ``k`` (1..7) of the square's symmetry group: rotations, then a mirror."""
    arr = np.array([list(r) for r in rows])
    arr = np.rot90(arr, k % 4)
    if k >= 4:
        arr = arr.T
    return ["".join(r) for r in arr]


def _facing_poses(grid: Any, kinds: np.ndarray) -> list[tuple[int, int, int]]:
    """Poses on a free cell facing a key, ball or box."""
    height, width = kinds.shape
    out = []
    for y in range(height):
        for x in range(width):
            obj = grid.get(x, y)
            if obj is None or obj.type not in _TYPES:
                continue
            # MiniGrid dirs 0 east, 1 south, 2 west, 3 north: stand opposite to face (x, y).
            for d, (dx, dy) in enumerate(((1, 0), (0, 1), (-1, 0), (0, -1))):
                ax, ay = x - dx, y - dy
                if 0 <= ax < width and 0 <= ay < height and kinds[ay, ax] == FREE:
                    out.append((ax, ay, d))
    return out


# ---------------------------------------------------------------------------- public API


def iter_corpus(
    n_samples: int, seed: int, image_size: int = 32, config: CorpusConfig | None = None
) -> Iterator[Sample]:
    """Yield ``n_samples`` samples, deterministically from ``seed``.

    A shorter corpus is a prefix of a longer one with the same seed and config, so the
    pretraining script can stream chunks without holding everything.
    """
    cfg = config or CorpusConfig()
    _check_config(cfg, image_size)
    if n_samples < 0:
        raise VlmAgentError(f"number of samples must be non-negative, not {n_samples}")
    rng = np.random.default_rng(seed)
    sources = [s for s, w in cfg.source_weights.items() if w > 0]
    weights = np.array([cfg.source_weights[s] for s in sources], dtype=np.float64)
    weights /= weights.sum()
    gen = _Generator(cfg, image_size)
    made, barren = 0, 0
    while made < n_samples:
        source = sources[int(rng.choice(len(sources), p=weights))]
        if source.lower().startswith("frozenlake"):
            scene = gen.frozenlake_scene(source, rng)
        else:
            scene = gen.minigrid_scene(source, rng)
        before = made
        for sample in scene:
            # Belt and braces: the config check already refused forbidden sources.
            assert forbidden_reason(sample.source, sample.size) is None
            yield sample
            made += 1
            if made == n_samples:
                return
        # e.g. only "trap" (a FrozenLake task) asked of MiniGrid sources: fail, don't spin.
        barren = barren + 1 if made == before else 0
        if barren > 1000:
            raise VlmAgentError("no task with a positive weight applies to these sources")


def generate_corpus(
    n_samples: int, seed: int, image_size: int = 32, config: CorpusConfig | None = None
) -> list[Sample]:
    """The whole corpus as a list (``n_samples`` at 32x32 take about 3.5 KB each)."""
    return list(iter_corpus(n_samples, seed, image_size, config))


def action_label_counts(samples: Iterable[Sample]) -> dict[str, Counter[str]]:
    """Per source, how often each action is the answer of an ``action`` sample."""
    out: dict[str, Counter[str]] = {}
    for s in samples:
        if s.task == "action":
            out.setdefault(s.source, Counter())[parse_action_answer(s.answer) or "?"] += 1
    return out


def task_counts(samples: Iterable[Sample]) -> Mapping[str, int]:
    """How many samples each task has."""
    return Counter(s.task for s in samples)
