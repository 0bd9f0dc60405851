"""The one episode loop: a queue of seeded episodes played on a few envs side by side,
the states of the running ones batched for one policy call per step.

Evaluation (:func:`vlmagent.evaluate.evaluate`), PPO's batches of complete episodes for
the group estimators (:func:`vlmagent.ppo.rollout.collect_episodes`) and the benches use
it. What the policy does with a batch is the caller's ``decide(batch, episodes)``: it
returns one action per row and, per row, anything to keep with the step (log-probabilities,
an inspection for the viewer). An env whose episode ends starts the next queued episode
at once, in the same slot; with no episode left it stops being stepped or scored.
"""

from __future__ import annotations

import contextlib
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vlmagent import threads

#: ``decide(batch, episodes) -> (actions, infos)``: ``batch`` is ``{"image": (B, H, W, 3),
#: "text": B strings}`` of the running episodes, ``episodes`` their indices in the queue.
Decide = Callable[[dict[str, Any], list[int]], tuple[Sequence[int], Sequence[Any]]]


@dataclass
class Step:
    """One step of a played episode."""

    obs: dict[str, Any]
    """The observation the action was taken from (None when not kept)."""
    action: int
    reward: float
    terminated: bool
    truncated: bool
    info: Any = None
    """What ``decide`` returned for this step."""
    label: Any = None
    """What ``label(env)`` said of the env before the step (e.g. its state key,
    :meth:`vlmagent.envs.wrappers.TextObservation.state_key`, or the oracle's actions)."""


@dataclass
class PlayedEpisode:
    """One finished episode."""

    index: int
    seed: int
    ret: float = 0.0
    length: int = 0
    steps: list[Step] = field(default_factory=list)
    """Every step, when kept (see ``keep`` of :func:`play_episodes`)."""
    final_obs: dict[str, Any] | None = None


def quiet(fn: Callable[[], Any]) -> Any:
    """``fn()`` with stdout swallowed (BabyAI prints 'Sampling rejected: ...' on resets)."""
    with contextlib.redirect_stdout(io.StringIO()):
        return fn()


def sampling(agent: Any, rng: Any) -> Decide:
    """A ``decide`` for :func:`play_episodes` that samples every running env's action from
    ``agent``'s policy with the one ``torch.Generator`` ``rng`` (no step info)."""
    import torch

    def decide(batch: dict[str, Any], running: list[int]) -> tuple[list[int], list[None]]:
        probs = agent.action_probs(batch)
        return ([int(torch.multinomial(probs[i], 1, generator=rng))
                 for i in range(len(running))], [None] * len(running))

    return decide


def play_episodes(
    envs: Sequence[Any],
    seeds: Sequence[int],
    decide: Decide,
    *,
    keep: Callable[[int], bool] = lambda i: True,
    label: Callable[[Any], Any] | None = None,
    on_episode: Callable[[PlayedEpisode], None] | None = None,
    observations: bool = True,
) -> list[PlayedEpisode]:
    """Play episode ``i`` from ``env.reset(seed=seeds[i])`` for every i, on ``envs``
    side by side; returns them in queue order. ``keep(i)``: keep episode i's steps
    (with their observations unless ``observations`` is False); ``label(env)``: kept with
    each step, taken before it; ``on_episode`` is called as each one ends."""
    pending = list(range(len(seeds)))
    done: dict[int, PlayedEpisode] = {}
    slots: list[tuple[PlayedEpisode, dict[str, Any]] | None] = [None] * len(envs)

    def start(k: int) -> None:
        i = pending.pop(0)
        obs, _ = quiet(lambda: envs[k].reset(seed=int(seeds[i])))
        slots[k] = (PlayedEpisode(i, int(seeds[i])), obs)

    for k in range(min(len(envs), len(pending))):
        start(k)
    while any(s is not None for s in slots):
        threads.adapt()
        active = [k for k, s in enumerate(slots) if s is not None]
        batch = {"image": np.stack([slots[k][1]["image"] for k in active]),
                 "text": [slots[k][1]["text"] for k in active]}
        actions, infos = decide(batch, [slots[k][0].index for k in active])
        for row, k in enumerate(active):
            episode, obs = slots[k]
            tag = label(envs[k]) if label is not None else None
            a = int(actions[row])
            nxt, reward, terminated, truncated, _ = quiet(lambda k=k, a=a: envs[k].step(a))
            episode.ret += float(reward)
            episode.length += 1
            if keep(episode.index):
                episode.steps.append(Step(obs if observations else None, a, float(reward),
                                          bool(terminated),
                                          bool(truncated), infos[row], tag))
            slots[k] = (episode, nxt)
            if terminated or truncated:
                episode.final_obs = nxt
                done[episode.index] = episode
                slots[k] = None
                if on_episode is not None:
                    on_episode(episode)
                if pending:
                    start(k)
    return [done[i] for i in range(len(seeds))]
