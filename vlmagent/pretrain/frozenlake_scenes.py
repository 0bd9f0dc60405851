"""The corpus's FrozenLake scenes: random maps of the non-benchmark sizes, each with a few
agent poses, and their questions and answers.

A map is drawn as the env draws one (``generate_random_map`` with the env's frozen
probability), then with probability ``frozenlake_transform_prob`` rotated or mirrored
(:func:`_dihedral`): the env's maps keep the goal south-east, which would make "right"
and "down" the only optimal moves the corpus ever shows. Each pose is a frozen cell from
which the goal can be reached, with a random last-action name; the frame comes from
:class:`vlmagent.envs.render.FrozenLakeRenderer` and the text from
:func:`vlmagent.envs.describe.describe_frozenlake`, exactly as the env would give them.
The 8x8 maps (the benchmark) are refused before this module is reached
(:func:`vlmagent.pretrain.corpus.forbidden_reason`).
"""

from __future__ import annotations

import re
from collections.abc import Iterator

import numpy as np

from vlmagent.envs.describe import describe_frozenlake
from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS
from vlmagent.envs.render import FrozenLakeRenderer
from vlmagent.pretrain.corpus_config import (
    CorpusConfig,
    Sample,
    best_names,
    pick_task,
    value_target,
)
from vlmagent.pretrain.oracle import (
    frozenlake_best_actions,
    frozenlake_distances,
    frozenlake_trap_moves,
)
from vlmagent.pretrain.scene_text import (
    action_answer,
    cap,
    caption_qa,
    generation_answer,
    generation_prompt,
    seen_things,
    with_text,
    yes_no,
)
from vlmagent.prompts import DEFAULT_STATE_TEMPLATE

_COMPASS = ("north", "west", "east", "south")
#: The tasks a FrozenLake pose can be asked (every one but MiniGrid's ``compare``).
FROZENLAKE_TASKS = ("caption", "spatial", "action", "closer", "trap", "generate")


def frozenlake_size(source: str) -> int | None:
    """N of a ``frozenlake-NxN`` source, or None if ``source`` is not spelled so."""
    m = re.fullmatch(r"frozenlake-(\d+)x(\d+)", source)
    if not m or m.group(1) != m.group(2):
        return None
    return int(m.group(1))


class FrozenLakeScenes:
    """Turns (``frozenlake-NxN`` source, RNG) into samples; holds the frame renderer."""

    def __init__(self, cfg: CorpusConfig, image_size: int) -> None:
        self.cfg = cfg
        self.renderer = FrozenLakeRenderer(image_size)

    def scene(self, source: str, rng: np.random.Generator) -> Iterator[Sample]:
        """One random map and ``poses_per_scene`` samples on it (fewer where no task
        with a positive weight applies)."""
        from gymnasium.envs.toy_text.frozen_lake import generate_random_map

        cfg = self.cfg
        n = frozenlake_size(source)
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
            task = pick_task(cfg, rng, FROZENLAKE_TASKS)
            if task is None:
                continue
            prompt, answer = self._qa(task, description, best, traps, rng)
            yield Sample(
                image=self.renderer.render(desc, row * n + col),
                prompt=prompt,
                answer=answer,
                task=task,
                source=source,
                size=n,
                description=description,
                best_actions=best_names(task, best, FROZENLAKE_ACTIONS),
                value=(value_target(cfg, int(dist[row, col]), None) if task == "action"
                       else None),
            )

    def _qa(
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
            return (generation_prompt(description, FROZENLAKE_ACTIONS),
                    generation_answer(reasoning(description, self.cfg.trap_conclusions),
                                      action))
        if task == "closer":
            action = FROZENLAKE_ACTIONS[best[int(rng.integers(len(best)))]]
            q = "Which move brings me closer to the goal?"
            return with_text(description, q, rng, p), cap(action) + "."
        if task == "trap":
            q = "Which moves lead into a trap?"
            names = ", ".join(FROZENLAKE_ACTIONS[a] for a in traps) or "none"
            return with_text(description, q, rng, p), names
        if task == "caption":
            return caption_qa(description, rng)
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
                a = cap(here[0]) + "." if here else "Nothing."
            else:
                q = f"Is there a {kind} 1 step to my {d}?"
                a = yes_no(kind, f"1 step to my {d}", f"a {kind}" in here)
        return with_text(description, q, rng, p), a


def reasoning(description: str, trap_conclusions: bool = False) -> str:
    """What a FrozenLake ``generate`` sample thinks: where the goal is, each trap next to
    the agent (with ``trap_conclusions``, and the move it rules out)."""
    things = seen_things(description)
    goals = [f"The goal is {w}." for t, w in things if t == "the goal"]
    traps = []
    for thing, where in things:
        if thing == "a trap":
            near = trap_conclusions and where.startswith("1 step to my ")
            ruled_out = f", so I don't move {where.removeprefix('1 step to my ')}" if near else ""
            traps.append(f"A trap is {where}{ruled_out}.")
    return " ".join(goals + traps)


def _dihedral(rows: list[str], k: int) -> list[str]:
    """Transform ``k`` (1..7) of the square's symmetry group: rotations, then a mirror."""
    arr = np.array([list(r) for r in rows])
    arr = np.rot90(arr, k % 4)
    if k >= 4:
        arr = arr.T
    return ["".join(r) for r in arr]
