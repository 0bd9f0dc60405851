"""The random baseline: a uniform policy with zero values, behind the same interface."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from vlmagent.agents.base import Agent, Obs


def batch_size(obs: Obs) -> int:
    """Number of observations in a batched observation dict."""
    if "image" in obs:
        return len(obs["image"])
    return len(obs["text"])


class RandomAgent(Agent):
    """Uniform over actions. ``act`` samples from torch's global RNG, so seeding torch
    makes runs reproducible."""

    kind = "random"
    has_value = False

    def __init__(self, action_names: Sequence[str]) -> None:
        super().__init__(action_names)

    def policy(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        b = batch_size(obs)
        return torch.zeros(b, self.num_actions), torch.zeros(b)
