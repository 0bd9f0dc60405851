"""Run an agent for whole episodes on fixed evaluation seeds; zeroshot, eval and the trainer's
periodic evaluation all use this.

Evaluation seeds are disjoint from training seeds: training resets its envs with small
seeds (``seed + rank * num_envs + i``) and lets them run on, while episode ``i`` of an
evaluation with seed ``s`` resets with ``EVAL_SEED_BASE + 1000 * s + i``. Each episode
samples its actions from its own torch Generator seeded with its env seed, so results do
not depend on how many episodes run side by side, and an evaluation neither reads nor
disturbs the global RNG (a training run that evaluates stays exactly reproducible).

With ``record=N`` the first N episodes are also kept step by step (:class:`EpisodeRecord`:
what the policy saw and computed, from :meth:`Agent.inspect`, and what happened) for the
episode viewer (:mod:`vlmagent.viewer`); without it nothing is kept and nothing extra runs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlmagent import threads

#: First evaluation seed; far above any training seed.
EVAL_SEED_BASE = 10_000_000


def eval_seeds(seed: int, episodes: int) -> list[int]:
    """The env seeds of an evaluation: the same for every agent given (seed, episodes)."""
    return [EVAL_SEED_BASE + 1000 * int(seed) + i for i in range(int(episodes))]


def success_rate(returns: Any) -> float:
    """The project's one definition of success: a positive return (every env here pays
    only on success). NaN for no episodes."""
    returns = np.asarray(returns, dtype=np.float64)
    return float((returns > 0).mean()) if returns.size else float("nan")


@dataclass
class StepRecord:
    """One step of a recorded episode: the observation, what the policy made of it (see
    :class:`vlmagent.agents.base.Inspection`), the action taken and what followed."""

    #: The observation image, uint8 (H, W, 3), as the env gave it.
    image: np.ndarray
    #: The observation's description.
    text: str
    #: (A,) action probabilities; None for a policy that writes its action.
    probs: np.ndarray | None
    action: int
    reward: float
    terminated: bool
    truncated: bool
    #: V(s), or None when the agent has no value estimate.
    value: float | None = None
    #: (A,) the VLM's per-action log-likelihoods, or None.
    scores: np.ndarray | None = None
    state_prompt: str | None = None
    model_prompts: list[str] | None = None
    #: The image as the model received it (after its own resizing), or None.
    model_image: np.ndarray | None = None
    #: A generating policy's written output (None for the other policies) ...
    generated: str | None = None
    #: ... and what was read from it: why it is (not) a valid action
    #: (:data:`vlmagent.answers.REASONS`); an invalid step took the fallback action.
    answer: str | None = None


@dataclass
class EpisodeRecord:
    """A whole recorded episode: its env seed, every step, and the final observation."""

    seed: int
    steps: list[StepRecord]
    final_image: np.ndarray
    final_text: str

    @property
    def ret(self) -> float:
        return float(sum(s.reward for s in self.steps))

    @property
    def length(self) -> int:
        return len(self.steps)

    @property
    def success(self) -> bool:
        """Whether the episode succeeded (:func:`success_rate`'s definition)."""
        return success_rate([self.ret]) == 1.0


@dataclass
class EpisodeStats:
    """Per-episode results of an evaluation and their summary."""

    returns: list[float]
    lengths: list[int]
    seeds: list[int] = field(default_factory=list)
    #: Per episode, the steps a generating policy gave no valid action on (the fallback
    #: was taken); None for the other policies.
    invalid: list[int] | None = None
    #: The recorded episodes (``evaluate(record=N)``), in seed order; not serialized.
    records: list[EpisodeRecord] = field(default_factory=list, repr=False, compare=False)

    @property
    def episodes(self) -> int:
        return len(self.returns)

    @property
    def mean_return(self) -> float:
        return float(np.mean(self.returns)) if self.returns else float("nan")

    @property
    def std_return(self) -> float:
        return float(np.std(self.returns)) if self.returns else float("nan")

    @property
    def success_rate(self) -> float:
        """Fraction of successful episodes (:func:`success_rate`)."""
        return success_rate(self.returns)

    @property
    def mean_length(self) -> float:
        return float(np.mean(self.lengths)) if self.lengths else float("nan")

    @property
    def invalid_share(self) -> float | None:
        """Invalid steps among all steps (None: not a generating policy)."""
        if self.invalid is None:
            return None
        steps = sum(self.lengths)
        return sum(self.invalid) / steps if steps else 0.0

    @property
    def ci95(self) -> tuple[float, float]:
        """Normal-approximation 95% confidence interval of the mean return."""
        n = self.episodes
        if n < 2:
            return (self.mean_return, self.mean_return)
        half = 1.96 * float(np.std(self.returns, ddof=1)) / math.sqrt(n)
        return (self.mean_return - half, self.mean_return + half)

    def to_dict(self) -> dict[str, Any]:
        lo, hi = self.ci95
        return {
            "episodes": self.episodes,
            "mean_return": self.mean_return,
            "std_return": self.std_return,
            "success_rate": self.success_rate,
            "mean_length": self.mean_length,
            "ci95_low": lo,
            "ci95_high": hi,
            "returns": [float(r) for r in self.returns],
            "lengths": [int(n) for n in self.lengths],
            "seeds": [int(s) for s in self.seeds],
            **({} if self.invalid is None else {
                "invalid_share": self.invalid_share,
                "invalid": [int(n) for n in self.invalid]}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeStats:
        invalid = d.get("invalid")
        return cls(list(d["returns"]), list(d["lengths"]), list(d.get("seeds", [])),
                   None if invalid is None else [int(n) for n in invalid])


def evaluate(
    agent: Any,
    env_name: str,
    *,
    episodes: int = 20,
    seed: int = 0,
    greedy: bool = False,
    env_options: dict[str, Any] | None = None,
    num_envs: int = 4,
    on_episode: Callable[[int, float, int], None] | None = None,
    record: int = 0,
) -> EpisodeStats:
    """Run ``episodes`` episodes of ``agent`` on env ``env_name`` (seeds from :func:`eval_seeds`).

    Up to ``num_envs`` episodes run side by side so batched agents (the VLM) score several
    states per call; results are reported in seed order regardless. ``on_episode(done,
    return, length)`` is called as episodes finish (for progress bars). The first
    ``record`` episodes are kept step by step in the result's ``records`` (the same actions:
    the probabilities come from the same forward, :meth:`Agent.inspect`). The torch
    thread count follows the machine's load meanwhile (:mod:`vlmagent.threads`).
    """
    with threads.adaptive():
        return _evaluate(agent, env_name, episodes=episodes, seed=seed, greedy=greedy,
                         env_options=env_options, num_envs=num_envs, on_episode=on_episode,
                         record=record)


def _evaluate(agent: Any, env_name: str, *, episodes: int, seed: int, greedy: bool,
              env_options: dict[str, Any] | None, num_envs: int,
              on_episode: Callable[[int, float, int], None] | None, record: int
              ) -> EpisodeStats:
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes

    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    seeds = eval_seeds(seed, episodes)
    envs = [make_env(env_name, **(env_options or {})) for _ in range(min(num_envs, episodes))]
    # Each episode samples from its own generator, seeded with its env seed: the result
    # does not depend on batching, and two agents share their random numbers.
    rngs: dict[int, torch.Generator] = {}

    invalid = [0] * len(seeds) if getattr(agent, "generates", False) else None

    def decide(batch: dict[str, Any], running: list[int]) -> tuple[list[int], list[Any]]:
        gens = [rngs.setdefault(i, torch.Generator().manual_seed(seeds[i])) for i in running]
        choice = agent.choose(batch, gens, greedy, inspect=any(i < record for i in running))
        if invalid is not None:
            for i, sample in zip(running, choice.samples, strict=True):
                invalid[i] += int(not sample.valid)
        return choice.actions, [(choice, row) for row in range(len(running))]

    finished = [0]

    def count(ep: Any) -> None:
        finished[0] += 1
        rngs.pop(ep.index, None)
        if on_episode is not None:
            on_episode(finished[0], ep.ret, ep.length)

    try:
        played = play_episodes(envs, seeds, decide, keep=lambda i: i < record,
                               on_episode=count)
    finally:
        for env in envs:
            env.close()
    records = [EpisodeRecord(ep.seed, [_step_record(st) for st in ep.steps],
                             ep.final_obs["image"], ep.final_obs["text"])
               for ep in played if ep.index < record]
    return EpisodeStats([ep.ret for ep in played], [ep.length for ep in played], seeds,
                        invalid, records)


def _step_record(step: Any) -> StepRecord:
    """A played step whose info is ``(choice, row)`` (the :class:`~vlmagent.agents.base.
    Choice` of the batch it was in, with its inspection) as a :class:`StepRecord`."""
    choice, row = step.info
    seen = choice.inspection
    sample = None if choice.samples is None else choice.samples[row]
    obs = step.obs
    return StepRecord(
        image=np.asarray(obs["image"]),
        text=str(obs["text"]),
        probs=None if seen.probs is None else seen.probs[row].double().numpy(),
        action=int(step.action),
        reward=float(step.reward),
        terminated=bool(step.terminated),
        truncated=bool(step.truncated),
        value=None if seen.values is None else float(seen.values[row]),
        scores=None if seen.scores is None else seen.scores[row].double().numpy(),
        state_prompt=seen.state_prompts[row],
        model_prompts=seen.model_prompts[row],
        model_image=seen.model_images[row],
        generated=None if sample is None else sample.text,
        answer=None if sample is None else sample.parsed.reason,
    )

