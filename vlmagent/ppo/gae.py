"""Generalized advantage estimation over a (T, N) rollout of gymnasium 1.x vector envs.

How this departs from the textbook (and from CleanRL's ``ppo.py``):

- **Termination and truncation are different.** A terminated step has no future
  (``delta = r - V(s)``). A time-limit truncation bootstraps from the value of the final
  observation (``delta = r + gamma * V(s_final) - V(s)``), as stable-baselines3 does;
  CleanRL treats both as termination. Either way the lambda-chain stops at the episode
  end.
- **Next-step autoreset.** Gymnasium >= 1.0 vector envs reset an env on the step AFTER
  it finished: that step ignores the action and returns the reset observation with
  reward 0 and no done flag. So after a done at step t, the observation stored at t+1 is
  the episode's *final* observation, and the value the rollout computed for it is
  exactly the ``V(s_final)`` a truncation needs: ``values[t + 1]`` (or ``next_value`` at
  the end of the rollout). No extra forward pass is needed.
- **Autoreset steps are not transitions.** The step taken from a final observation is
  a fake transition (its action was ignored). It gets ``valid = False``: advantage 0,
  return = its own value, and the trainer drops it from every loss, from advantage
  normalization and from explained variance. Because the step before it is done, no
  real step ever chains into it.
"""

from __future__ import annotations

import torch


def valid_mask(
    terminated: torch.Tensor, truncated: torch.Tensor, first_done: torch.Tensor
) -> torch.Tensor:
    """Which steps are real transitions, (T, N) bool.

    Step t is an autoreset step (not real) when its env was done at step t-1;
    ``first_done`` (N,) says whether each env was done at the last step of the previous
    rollout (all False at the very start).
    """
    done = terminated.bool() | truncated.bool()  # (T, N)
    prev_done = torch.cat([first_done.bool().view(1, -1), done[:-1]], dim=0)  # (T, N)
    return ~prev_done


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    next_value: torch.Tensor,
    *,
    valid: torch.Tensor | None = None,
    gamma: float,
    lam: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (both (T, N)) of a rollout.

    Args:
        rewards: (T, N) reward of the step taken at t.
        values: (T, N) value of the observation the step at t was taken from.
        terminated: (T, N) the step at t terminated its episode.
        truncated: (T, N) the step at t was cut by a time limit. When both flags are
            set, termination wins (no bootstrap).
        next_value: (N,) value of the observation after the last step (the final
            observation if the last step ended an episode).
        valid: (T, N) real transitions (see :func:`valid_mask`); invalid steps get
            advantage 0 and return = value. ``None`` means all valid.
        gamma: discount.
        lam: GAE lambda.
    """
    num_steps = rewards.shape[0]
    values = values.float()
    terminated = terminated.bool()
    truncated = truncated.bool()
    # V(s_{t+1}) for every t: the next stored observation, which after a done step is
    # the final observation (next-step autoreset).
    next_values = torch.cat([values[1:], next_value.float().view(1, -1)], dim=0)  # (T, N)
    not_terminated = (~terminated).float()
    not_done = (~(terminated | truncated)).float()
    deltas = rewards.float() + gamma * not_terminated * next_values - values  # (T, N)
    advantages = torch.zeros_like(values)
    last = torch.zeros_like(values[0])  # (N,)
    for t in reversed(range(num_steps)):
        last = deltas[t] + gamma * lam * not_done[t] * last
        advantages[t] = last
    if valid is not None:
        advantages = advantages * valid.float()
    return advantages, advantages + values
