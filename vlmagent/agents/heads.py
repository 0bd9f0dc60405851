"""The VLM agent's trainable heads beside the LoRA adapters: the value head (critic) and
the residual policy head (``--policy-head``), and how the head's logits join Eq. 1's."""

from __future__ import annotations

import torch
from torch import nn

VALUE_HEAD_FILE = "value_head.safetensors"
POLICY_HEAD_FILE = "policy_head.safetensors"
#: Parameter tensors of :class:`ValueHead` (three Linear layers' weights and biases) and
#: of :class:`PolicyHead` (two).
VALUE_HEAD_TENSORS = 6
POLICY_HEAD_TENSORS = 4


def value_head_parameters(hidden: int) -> int:
    """Parameter count of :class:`ValueHead` (without building it)."""
    return hidden * 1024 + 1024 + 1024 * 512 + 512 + 512 + 1


class ValueHead(nn.Module):
    """hidden -> 1024 -> 512 -> 1, fp32."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(hidden, 1024), nn.Tanh(), nn.Linear(1024, 512), nn.Tanh(),
            nn.Linear(512, 1),
        )

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h.float()).squeeze(-1)


#: Width of :class:`PolicyHead`'s hidden layer.
POLICY_HEAD_WIDTH = 256


def policy_head_parameters(hidden: int, num_actions: int) -> int:
    """Parameter count of :class:`PolicyHead` (without building it)."""
    return hidden * POLICY_HEAD_WIDTH + POLICY_HEAD_WIDTH + (POLICY_HEAD_WIDTH + 1) * num_actions


class PolicyHead(nn.Module):
    """hidden -> 256 -> one logit per action, fp32; the last layer starts at zero, so the
    head adds nothing until it is trained (the untrained policy is the zero-shot one)."""

    def __init__(self, hidden: int, num_actions: int) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(hidden, POLICY_HEAD_WIDTH), nn.Tanh(),
                                 nn.Linear(POLICY_HEAD_WIDTH, num_actions))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.net(h.float())


def policy_logits(scores: torch.Tensor, head: torch.Tensor, cutoff: float = 0.0
                  ) -> torch.Tensor:
    """The policy's logits (B, A) from the Eq. 1 scores and the head's logits (both (B, A)).

    ``scores + head``: the head is a residual on the model's prior. With ``cutoff`` > 0, an
    action whose score is more than ``cutoff`` nats below the state's best is taken as
    *unknown* to the model rather than as judged by it (action texts the bundled model
    never saw score more than 24 nats below the best, 60-100 in most states; on the
    paper's envs no action of it is ever 24 below, a few 12-16 on Fetch:
    `bench/priors.py`): it is scored as the state's average known action (the log of the
    known actions' mean probability), so it is tried and learned like the others instead
    of never being sampled. A state with no unknown action is scored as without the
    cutoff."""
    if cutoff > 0:
        best = scores.max(-1, keepdim=True).values
        unknown = scores < best - cutoff  # (B, A); the best action is always known
        known = scores.masked_fill(unknown, float("-inf"))
        average = (known.logsumexp(-1, keepdim=True)
                   - (~unknown).sum(-1, keepdim=True).to(scores.dtype).log())  # (B, 1)
        scores = torch.where(unknown, average, scores)
    return scores + head
