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


#: A logit that is 0 after the softmax in fp32 (exp underflows), without inf arithmetic.
_NEVER = -1e4


def mixed_logits(scores: torch.Tensor, head: torch.Tensor, mix: float = 0.0,
                 floor: float = 0.0) -> torch.Tensor:
    """The policy's logits (B, A) from the Eq. 1 scores and the head's logits (both (B, A)).

    Without a floor: ``scores + head``, the head a residual on the model's prior. With a
    ``floor`` > 0, an action the prior *rules out* (its score more than ``floor`` below the
    state's best: action texts the model never saw score 70-120 nats down, while on the
    paper's envs no action of the bundled model is ever 10 below) is scored at best minus
    ``floor``, so the head can lift it by ``floor`` nats instead of by a hundred; and with
    ``mix`` > 0, in a state that has ruled-out actions, the policy is the mixture

        (1 - mix) softmax(scores + head) + mix softmax(head over the ruled-out actions)

    so that each of them is tried from the start (``mix`` / their number each) and the
    head gets their gradient. A state with nothing ruled out is scored as without a floor:
    where the prior is only uncertain, it is left as it is (no exploration cost)."""
    if floor <= 0:
        return scores + head
    best = scores.max(-1, keepdim=True).values
    ruled_out = scores < best - floor  # (B, A)
    residual = torch.where(ruled_out, best - floor, scores) + head
    if mix <= 0:
        return residual
    weight = mix * ruled_out.any(-1, keepdim=True).to(residual.dtype)  # (B, 1): 0 or mix
    explore = head.masked_fill(~ruled_out, _NEVER).log_softmax(-1)  # the ruled-out ones
    return torch.logaddexp(torch.log1p(-weight) + residual.log_softmax(-1),
                           torch.log(weight) + explore)
