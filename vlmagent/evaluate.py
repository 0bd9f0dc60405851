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
    #: (A,) action probabilities.
    probs: np.ndarray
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
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> EpisodeStats:
        return cls(list(d["returns"]), list(d["lengths"]), list(d.get("seeds", [])))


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

    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    seeds = eval_seeds(seed, episodes)
    envs = [make_env(env_name, **(env_options or {})) for _ in range(min(num_envs, episodes))]
    returns: dict[int, float] = {}
    lengths: dict[int, int] = {}
    records: dict[int, EpisodeRecord] = {}
    pending = list(range(episodes))

    def start(k: int) -> dict[str, Any]:
        i = pending.pop(0)
        obs, _ = envs[k].reset(seed=seeds[i])
        rng = torch.Generator().manual_seed(seeds[i])
        steps: list[StepRecord] | None = [] if i < record else None
        return {"episode": i, "obs": obs, "ret": 0.0, "len": 0, "rng": rng, "steps": steps}

    slots: list[dict[str, Any] | None] = [start(k) for k in range(len(envs))]
    while any(s is not None for s in slots):
        threads.adapt()
        active = [k for k, s in enumerate(slots) if s is not None]
        batch = {
            "image": np.stack([slots[k]["obs"]["image"] for k in active]),
            "text": [slots[k]["obs"]["text"] for k in active],
        }
        recording = any(slots[k]["steps"] is not None for k in active)
        seen = agent.inspect(batch) if recording else None
        probs = seen.probs if seen is not None else agent.action_probs(batch).cpu()  # (B, A)
        for row, k in enumerate(active):
            slot = slots[k]
            if greedy:
                a = int(probs[row].argmax())
            else:
                a = int(torch.multinomial(probs[row], 1, generator=slot["rng"]))
            before = slot["obs"]
            obs, reward, terminated, truncated, _ = envs[k].step(a)
            if seen is not None and slot["steps"] is not None:
                slot["steps"].append(_step_record(seen, row, before, a, reward, terminated,
                                                  truncated))
            slot["ret"] += float(reward)
            slot["len"] += 1
            slot["obs"] = obs
            if terminated or truncated:
                returns[slot["episode"]] = slot["ret"]
                lengths[slot["episode"]] = slot["len"]
                if slot["steps"] is not None:
                    records[slot["episode"]] = EpisodeRecord(
                        seeds[slot["episode"]], slot["steps"], obs["image"], obs["text"])
                if on_episode is not None:
                    on_episode(len(returns), slot["ret"], slot["len"])
                slots[k] = start(k) if pending else None
    for env in envs:
        env.close()
    order = range(episodes)
    return EpisodeStats([returns[i] for i in order], [lengths[i] for i in order], seeds,
                        [records[i] for i in sorted(records)])


def _step_record(seen: Any, row: int, obs: dict[str, Any], action: int, reward: float,
                 terminated: bool, truncated: bool) -> StepRecord:
    """Row ``row`` of an :class:`~vlmagent.agents.base.Inspection` and its step's outcome."""
    return StepRecord(
        image=np.asarray(obs["image"]),
        text=str(obs["text"]),
        probs=seen.probs[row].double().numpy(),
        action=int(action),
        reward=float(reward),
        terminated=bool(terminated),
        truncated=bool(truncated),
        value=None if seen.values is None else float(seen.values[row]),
        scores=None if seen.scores is None else seen.scores[row].double().numpy(),
        state_prompt=seen.state_prompts[row],
        model_prompts=seen.model_prompts[row],
        model_image=seen.model_images[row],
    )

