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

This module holds what decides the corpus as a whole (which sources are allowed, which
source each scene comes from, the public API); each world builds its own scenes,
questions and answers: :mod:`vlmagent.pretrain.frozenlake_scenes` and
:mod:`vlmagent.pretrain.minigrid_scenes` (how MiniGrid poses are set without stepping the
env is told there), on the sample record and config of
:mod:`vlmagent.pretrain.corpus_config` and the text helpers of
:mod:`vlmagent.pretrain.scene_text`. The corpus's public names (:data:`__all__`: the
record, the config, the answer parsers) are importable from here, wherever they live.

Numpy only (no torch): the pretraining script imports this before it builds the model.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator, Mapping

import numpy as np

from vlmagent.errors import VlmAgentError
from vlmagent.pretrain.corpus_config import (
    DEFAULT_SOURCE_WEIGHTS,
    DEFAULT_TASK_WEIGHTS,
    FROZENLAKE_SIZES,
    TASK_NAMES,
    CorpusConfig,
    Sample,
    value_target,
)
from vlmagent.pretrain.frozenlake_scenes import FrozenLakeScenes, frozenlake_size
from vlmagent.pretrain.minigrid_scenes import PICKUP_VERBS, MiniGridScenes, paraphrase_pickup
from vlmagent.pretrain.scene_text import (
    CAPTION_PROMPTS,
    action_answer,
    generation_answer,
    generation_prompt,
    parse_action_answer,
    seen_things,
)

__all__ = [
    "CAPTION_PROMPTS",
    "DEFAULT_SOURCE_WEIGHTS",
    "DEFAULT_TASK_WEIGHTS",
    "FROZENLAKE_SIZES",
    "PICKUP_VERBS",
    "TASK_NAMES",
    "CorpusConfig",
    "Sample",
    "action_answer",
    "action_label_counts",
    "forbidden_reason",
    "generate_corpus",
    "generation_answer",
    "generation_prompt",
    "iter_corpus",
    "paraphrase_pickup",
    "parse_action_answer",
    "seen_things",
    "task_counts",
]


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
        n = frozenlake_size(source) if size is None else size
        if n == 8:
            return f"{source}: 8x8 FrozenLake maps are the benchmark"
    return None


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
            n = frozenlake_size(src)
            if n is None or n < 3:
                raise VlmAgentError(f"bad FrozenLake source {src!r}; write frozenlake-NxN, N >= 3")
        elif src not in _minigrid_ids():
            raise VlmAgentError(f"unknown corpus source {src!r}: not a MiniGrid/BabyAI id "
                                "(nor vlmagent/GoToAmongGrey-v0)")
    unknown = set(cfg.task_weights) - set(TASK_NAMES)
    if unknown:
        raise VlmAgentError(f"unknown corpus tasks {sorted(unknown)}; known: {TASK_NAMES}")
    if min(cfg.task_weights.values(), default=0) < 0 or sum(cfg.task_weights.values()) <= 0:
        raise VlmAgentError("task weights must be non-negative and not all zero")
    if min(cfg.facing_prob, cfg.facing_target_prob) < 0 or (
        cfg.facing_prob + cfg.facing_target_prob > 1
    ):
        raise VlmAgentError("facing probabilities must be non-negative and sum to at most 1")
    from vlmagent.pretrain.minigrid_scenes import REASONING_STYLES

    if cfg.minigrid_reasoning not in REASONING_STYLES:
        raise VlmAgentError(f"minigrid_reasoning {cfg.minigrid_reasoning!r}: choose one of "
                            f"{', '.join(REASONING_STYLES)}")
    if cfg.poses_per_scene < 1:
        raise VlmAgentError(f"poses per scene must be at least 1, not {cfg.poses_per_scene}")


def _minigrid_ids() -> set[str]:
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid-* and BabyAI-* ids)

    from vlmagent.pretrain.grey_room import ENV_ID

    return {k for k in gym.registry if k.startswith(("MiniGrid-", "BabyAI-"))} | {ENV_ID}


# ---------------------------------------------------------------------------- generator


class _Generator:
    """Turns (source, RNG) into samples, each source by its world's scene builder (which
    caches its envs or renderer)."""

    def __init__(self, cfg: CorpusConfig, image_size: int) -> None:
        self.cfg = cfg
        self.frozenlake = FrozenLakeScenes(cfg, image_size)
        self.minigrid = MiniGridScenes(cfg, image_size)

    def scene(self, source: str, rng: np.random.Generator) -> Iterator[Sample]:
        """The samples of one scene of ``source``."""
        if source.lower().startswith("frozenlake"):
            return self.frozenlake.scene(source, rng)
        return self.minigrid.scene(source, rng)

    def _value(self, distance: int, max_steps: int | None) -> float:
        """:func:`~vlmagent.pretrain.corpus_config.value_target` under this corpus's config."""
        return value_target(self.cfg, distance, max_steps)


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
        scene = gen.scene(source, rng)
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
