"""The one agent interface every policy implements (VLM, CNN, random, zero-shot).

CleanRL-style: ``act(obs) -> (actions, logprobs, values)`` and
``evaluate_actions(obs, actions) -> (logprobs, entropy, values)``. Subclasses only
implement :meth:`Agent.policy`, which maps a batched observation to action logits and
state values; sampling, log-probabilities and entropy are shared here so PPO, eval,
zero-shot and compare never branch on the agent type.

A batched observation is what a vector env returns: ``{"image": uint8 (B, H, W, 3),
"text": B strings}`` (numpy arrays or sequences; agents convert what they need).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.distributions import Categorical

Obs = Mapping[str, Any]


class Agent(nn.Module):
    """Base class of all policies. Subclasses set ``action_names`` and implement ``policy``."""

    #: Name used in checkpoints and result files ("vlm", "cnn", "random").
    kind: str = "agent"

    def __init__(self, action_names: Sequence[str]) -> None:
        super().__init__()
        self.action_names = list(action_names)

    @property
    def num_actions(self) -> int:
        return len(self.action_names)

    @property
    def device(self) -> torch.device:
        for p in self.parameters():
            return p.device
        return torch.device("cpu")

    def policy(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(logits (B, A), values (B,))`` for a batched observation."""
        raise NotImplementedError

    @torch.no_grad()
    def act(
        self, obs: Obs, greedy: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample (or, with ``greedy``, take the most likely) action for each observation."""
        actions, logprobs, values, _ = self.act_full(obs, greedy)
        return actions, logprobs, values

    @torch.no_grad()
    def act_full(
        self, obs: Obs, greedy: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`act` plus the log-probabilities of every action, (B, A): what PPO keeps
        to measure the exact KL between the rollout's policy and the updated one."""
        logits, values = self.policy(obs)
        dist = Categorical(logits=logits.float())
        actions = logits.argmax(-1) if greedy else dist.sample()
        return actions, dist.log_prob(actions), values.float(), dist.logits

    def evaluate_actions(
        self, obs: Obs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probabilities and entropy of ``actions`` under the current policy, and values."""
        logprob, entropy, values, _ = self.evaluate_full(obs, actions)
        return logprob, entropy, values

    def evaluate_full(
        self, obs: Obs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`evaluate_actions` plus the log-probabilities of every action, (B, A)."""
        logits, values = self.policy(obs)
        dist = Categorical(logits=logits.float())
        actions = actions.to(logits.device)
        return dist.log_prob(actions), dist.entropy(), values.float(), dist.logits

    @torch.no_grad()
    def action_probs(self, obs: Obs) -> torch.Tensor:
        """The policy's action probabilities, (B, A)."""
        logits, _ = self.policy(obs)
        return torch.softmax(logits.float(), dim=-1)

    def trainable_groups(self) -> dict[str, list[nn.Parameter]]:
        """Trainable parameters by optimizer group: ``{"policy": [...], "value": [...]}``.

        PPO gives each group its own learning rate. Agents with nothing to train return
        empty lists.
        """
        return {"policy": [], "value": []}

    def starting_policy(self) -> AbstractContextManager[Any] | None:
        """A context in which this agent acts as the policy training started from, or
        ``None`` when it cannot (the caller then compares with another baseline).

        For the VLM agent that is the zero-shot policy: the LoRA adapters start at zero
        (``B = 0``), so disabling them gives exactly the untrained model, at no cost.
        """
        return None

    def save_weights(self, directory: Path) -> None:
        """Write the trained weights into ``directory`` (an existing, empty-ish dir)."""

    def load_weights(self, directory: Path) -> None:
        """Load weights written by :meth:`save_weights`."""

    def describe(self) -> dict[str, Any]:
        """What a checkpoint's ``vlmagent.json`` needs to rebuild this agent."""
        return {"kind": self.kind, "action_names": self.action_names}
