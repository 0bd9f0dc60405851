"""The corpus's MiniGrid/BabyAI scenes: non-benchmark tasks reset with seeds from the
corpus RNG, a few agent poses on each, and their questions and answers.

Poses are set directly on the env (``agent_pos``/``agent_dir``) after moves simulated by
the oracle (:func:`vlmagent.pretrain.oracle.simulate_macro`), instead of stepping the
env, so a random walk can never end an episode (BabyAI would report a GoTo success) and
stepping costs nothing. Missions with a location ("the box behind you", PickupLoc) keep
the reset pose, which they refer to. Some poses are put right in front of an object, or
of a target of the mission, since random poses almost never are and "pick up" is right
only there.

Pickup missions are also paraphrased with a fixed list of English verbs for "pick up"
(:data:`PICKUP_VERBS`); see :mod:`vlmagent.pretrain.corpus` for why that list overlaps
Fetch's phrasings without any Fetch scene being used.
"""

from __future__ import annotations

import re
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np

from vlmagent.envs.describe import describe_minigrid
from vlmagent.envs.wrappers import minigrid_frame, quiet_reset
from vlmagent.errors import VlmAgentError
from vlmagent.pretrain.corpus_config import (
    CorpusConfig,
    Sample,
    best_names,
    pick_task,
    value_target,
)
from vlmagent.pretrain.oracle import (
    FREE,
    MACRO_NAMES,
    MOVE_MACROS,
    PICKUP,
    cell_kinds,
    env_task,
    front_pos,
    minigrid_best_actions,
    minigrid_distance,
    simulate_macro,
)
from vlmagent.pretrain.scene_text import (
    action_answer,
    cap,
    caption_qa,
    definite,
    generation_answer,
    generation_prompt,
    seen_things,
    with_text,
    yes_no,
)
from vlmagent.prompts import DEFAULT_STATE_TEMPLATE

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

_COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
_TYPES = ("key", "ball", "box")
_EGO = ("ahead of me", "behind me", "to my left", "to my right")
_AHEAD = "1 step ahead of me"


class MiniGridScenes:
    """Turns (MiniGrid/BabyAI id, RNG) into samples; caches one env per id."""

    def __init__(self, cfg: CorpusConfig, image_size: int) -> None:
        self.cfg = cfg
        self.image_size = image_size
        self.envs: dict[str, Any] = {}

    def _env(self, source: str) -> Any:
        if source not in self.envs:
            import gymnasium as gym

            from vlmagent.pretrain.grey_room import register

            register()  # the corpus's own env id
            self.envs[source] = gym.make(source).unwrapped
        return self.envs[source]

    def scene(self, source: str, rng: np.random.Generator) -> Iterator[Sample]:
        """One env reset and ``poses_per_scene`` samples on it (fewer where no task with a
        positive weight applies); the env is left in its reset pose."""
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
        target_phrase = mission_target(env)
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
            task_name = pick_task(cfg, rng, applicable)
            if task_name is None:
                continue
            prompt, answer = self._qa(
                task_name, description, best, target_phrase, rng,
                ahead_is_target=front_pos(x, y, d) in target_cells)
            value = None
            if task_name == "action":
                value = value_target(cfg, minigrid_distance(kinds, (x, y), d, targets, task),
                                     int(env.max_steps))
            yield Sample(
                image=np.ascontiguousarray(minigrid_frame(env, self.image_size)),
                prompt=prompt,
                answer=answer,
                task=task_name,
                source=source,
                size=int(env.width),
                description=description,
                best_actions=best_names(task_name, best, MACRO_NAMES),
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

    def _qa(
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
            thought = reasoning(description, target_phrase, ahead_is_target,
                                self.cfg.minigrid_reasoning)
            return (generation_prompt(description, MACRO_NAMES),
                    generation_answer(thought, action))
        if task == "compare":
            q = "Is the object ahead of me the one my mission asks for?"
            return f"{description}\n{q}", _compare_answer(description, target_phrase,
                                                          ahead_is_target)
        if task == "closer":
            action = MACRO_NAMES[best[int(rng.integers(len(best)))]]
            q = f"Which move brings me closer to {target_phrase}?"
            return with_text(description, q, rng, p), cap(action) + "."
        if task == "caption":
            return caption_qa(description, rng)
        things = seen_things(description)
        objects = Counter(t for t, _ in things if " wall" not in t)
        unique = [t for t, c in objects.items() if c == 1]
        r = rng.random()
        if unique and r < 0.45:
            thing = unique[int(rng.integers(len(unique)))]
            where = next(w for t, w in things if t == thing)
            q, a = f"Where is {definite(thing)}?", f"{cap(definite(thing))} is {where}."
        elif r < 0.6:
            absent = [
                f"a {c} {t}" for c in _COLORS for t in _TYPES if f"a {c} {t}" not in objects
            ]
            thing = absent[int(rng.integers(len(absent)))]
            q, a = f"Where is {definite(thing)}?", f"I don't see {thing}."
        elif r < 0.85:
            here = [t for t, w in things if w == "1 step ahead of me"]
            q = "What is 1 step ahead of me?"
            a = cap(here[0]) + "." if here else "Nothing."
        else:
            side = _EGO[int(rng.integers(len(_EGO)))]
            yes = any(" wall" in t and w == f"1 step {side}" for t, w in things)
            q, a = f"Is there a wall 1 step {side}?", yes_no("wall", f"1 step {side}", yes)
        return with_text(description, q, rng, p), a


def paraphrase_pickup(mission: str, rng: np.random.Generator) -> str:
    """``pick up the red ball`` -> e.g. ``go fetch a red ball`` (a verb from PICKUP_VERBS)."""
    m = re.match(r"^pick up (a|an|the) (.+)$", mission)
    if not m:
        return mission
    verb = PICKUP_VERBS[int(rng.integers(len(PICKUP_VERBS)))]
    # "a" is right for a unique object too (Fetch-style); "the" only when BabyAI chose it.
    article = m.group(1) if rng.random() < 0.5 else "a"
    return f"{verb} {article} {m.group(2)}"


def _object_ahead(description: str) -> str | None:
    """The key, ball or box 1 step ahead of the agent (``a blue key``), if any."""
    return next((t for t, w in seen_things(description)
                 if w == _AHEAD and t.split()[-1] in _TYPES), None)


def _matches(thing: str, target_phrase: str) -> bool:
    """Whether the description's ``thing`` (``a red ball``) fits the mission's phrase
    (``the red ball``, ``a ball``, ``the red object``)."""
    want = [w for w in target_phrase.split() if w not in ("a", "an", "the", "object")]
    return all(w in thing.split() for w in want)


#: The ways a MiniGrid ``generate`` sample may think (:attr:`CorpusConfig.minigrid_reasoning`).
REASONING_STYLES = ("target_first", "ahead_first", "quoted")


def mission_target(env: Any) -> str | None:
    """The phrase of the object a reset env's mission asks for (``the red ball``, ``a
    key``), or None (a mission to reach the goal): from the mission's words, or Fetch's
    from its target (its missions are phrased many ways; Fetch is never a corpus source)."""
    if hasattr(env, "targetType") and hasattr(env, "targetColor"):
        return f"a {env.targetColor} {env.targetType}"
    m = re.match(r"^(?:go to|pick up|get to) (.+)$", env.mission)
    return m.group(1) if m else None


def reasoning(description: str, target_phrase: str | None, ahead_is_target: bool,
              style: str = "target_first") -> str:
    """What a ``generate`` sample thinks on MiniGrid: where the nearest object the mission
    asks for is (or that none is in sight), and an object ahead that is not it; in the order
    and words of ``style`` (one of :data:`REASONING_STYLES`)."""
    if not target_phrase:
        return "I look for my goal."
    things = seen_things(description)
    wanted = definite(target_phrase)
    near = next(((t, w) for t, w in things if _matches(t, target_phrase)), None)
    if near is None:
        where = f"I don't see {wanted}."
    elif style == "quoted":  # the description's own line, so writing it is copying it
        where = f"I see {near[0]} {near[1]}."
    else:
        where = f"{cap(definite(near[0]))} is {near[1]}."
    ahead = _object_ahead(description)
    if ahead is None or ahead_is_target:
        return where
    not_it = f"{cap(ahead)} is {_AHEAD}, not {wanted}."
    return f"{not_it} {where}" if style == "ahead_first" else f"{where} {not_it}"


def _compare_answer(description: str, target_phrase: str | None, ahead_is_target: bool
                    ) -> str:
    """The answer of a ``compare`` sample (an object is 1 step ahead)."""
    ahead = _object_ahead(description) or "nothing"
    wanted = definite(target_phrase or "my goal")
    if ahead_is_target:
        return f"Yes, {definite(ahead)} is {_AHEAD}."
    return f"No, {ahead} is {_AHEAD}, not {wanted}."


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
