"""The one agent interface every policy implements (VLM, CNN, random, zero-shot).

CleanRL-style: ``act(obs) -> (actions, logprobs, values)`` and
``evaluate_actions(obs, actions) -> (logprobs, entropy, values)``. Subclasses only
implement :meth:`Agent.policy`, which maps a batched observation to action logits and
state values; sampling, log-probabilities and entropy are shared here so PPO, eval,
zero-shot and compare never branch on the agent type. The rollout steps with
:meth:`Agent.decide`, evaluation with :meth:`Agent.choose`; a policy that writes its
action instead of giving a distribution over them (the generating VLM,
:mod:`vlmagent.agents.generate`) overrides those two, :meth:`Agent.value` and
:meth:`Agent.evaluate_full`, and returns what it wrote in :attr:`Decision.samples`.

A batched observation is what a vector env returns: ``{"image": uint8 (B, H, W, 3),
"text": B strings}`` (numpy arrays or sequences; agents convert what they need).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Categorical

Obs = Mapping[str, Any]


@dataclass
class Inspection:
    """What a policy saw and computed for a batch of B observations (the episode viewer's
    data, from :meth:`Agent.inspect`)."""

    #: (B, A) fp32 action probabilities: exactly what :meth:`Agent.action_probs` returns.
    probs: torch.Tensor
    #: (B,) value estimates V(s), or None when the agent has none (the random agent).
    values: torch.Tensor | None
    #: (B, A) the logits under their own name when they mean more than logits (the VLM's
    #: are each action's log-likelihood, Eq. 1); None otherwise.
    scores: torch.Tensor | None
    #: Per observation: the state prompt the policy read (None: it reads no text).
    state_prompts: list[str | None]
    #: Per observation: the model's full input text, one per action (None: no text).
    model_prompts: list[list[str] | None]
    #: Per observation: the image as the model received it, uint8 (h, w, 3) after its own
    #: resizing (None: it reads no image, or the image cannot be shown as one picture).
    model_images: list[np.ndarray | None]


@dataclass
class Decision:
    """What a policy decided for a batch of B observations (:meth:`Agent.decide`)."""

    #: (B,) the env actions.
    actions: torch.Tensor
    #: (B,) log-probability of what was sampled: the action, or for a generating policy the
    #: written sequence (:mod:`vlmagent.generation`).
    logprobs: torch.Tensor
    #: (B,) value estimates.
    values: torch.Tensor
    #: (B, A) every action's log-probability (for PPO's exact KL); None for a policy
    #: that writes its action (no closed form over the actions).
    all_logprobs: torch.Tensor | None
    #: Per observation, what a generating policy wrote
    #: (:class:`vlmagent.generation.Generated`); None for the other policies.
    samples: list[Any] | None = None

    @property
    def invalid(self) -> torch.Tensor:
        """(B,) True where the policy gave no valid action (the fallback was taken)."""
        if self.samples is None:
            return torch.zeros(len(self.actions), dtype=torch.bool)
        return torch.tensor([not s.valid for s in self.samples], dtype=torch.bool)


@dataclass
class Choice:
    """An evaluation step's actions (:meth:`Agent.choose`) and what the viewer shows."""

    actions: list[int]
    #: (B, A) the action probabilities the actions were drawn from (None: a policy that
    #: writes its action).
    probs: torch.Tensor | None
    #: The batch's :class:`Inspection` when asked for.
    inspection: Inspection | None = None
    #: Per observation, what a generating policy wrote (None for the other policies).
    samples: list[Any] | None = None


class Agent(nn.Module):
    """Base class of all policies. Subclasses set ``action_names`` and implement ``policy``."""

    #: Name used in checkpoints and result files ("vlm", "cnn", "random").
    kind: str = "agent"
    #: Whether ``policy``'s values are an estimate (the random agent's zeros are not).
    has_value: bool = True
    #: What ``policy``'s logits are, when they are more than logits (the VLM's: each
    #: action's log-likelihood); None for plain logits.
    score_name: str | None = None
    #: Whether the policy writes its action (:mod:`vlmagent.generation`) instead of
    #: giving a distribution over the actions.
    generates: bool = False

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
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`act` plus the log-probabilities of every action, (B, A): what PPO keeps
        to measure the exact KL between the rollout's policy and the updated one."""
        d = self.decide(obs, greedy)
        return d.actions, d.logprobs, d.values, d.all_logprobs

    @torch.no_grad()
    def decide(self, obs: Obs, greedy: bool = False) -> Decision:
        """The rollout's step: sample (or, with ``greedy``, take the most likely) action for
        each observation, with what PPO keeps of it (:class:`Decision`)."""
        logits, values = self.policy(obs)
        dist = Categorical(logits=logits.float())
        actions = logits.argmax(-1) if greedy else dist.sample()
        return Decision(actions, dist.log_prob(actions), values.float(), dist.logits)

    def choose(self, obs: Obs, generators: Sequence[torch.Generator], greedy: bool = False,
               inspect: bool = False) -> Choice:
        """An evaluation step: row ``b``'s action drawn with ``generators[b]`` (each
        episode its own generator, so results do not depend on batching), or the most
        likely one with ``greedy``; with ``inspect`` also the batch's :meth:`inspect`,
        from the same forward."""
        seen = self.inspect(obs) if inspect else None
        probs = seen.probs if seen is not None else self.action_probs(obs).cpu()  # (B, A)
        if greedy:
            actions = [int(probs[b].argmax()) for b in range(len(probs))]
        else:
            actions = [int(torch.multinomial(probs[b], 1, generator=g))
                       for b, g in enumerate(generators)]
        return Choice(actions, probs, seen)

    @torch.no_grad()
    def value(self, obs: Obs) -> torch.Tensor:
        """(B,) the value estimates V(s) alone."""
        return self.policy(obs)[1]

    def evaluate_actions(
        self, obs: Obs, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probabilities and entropy of ``actions`` under the current policy, and values."""
        logprob, entropy, values, _ = self.evaluate_full(obs, actions)
        return logprob, entropy, values

    def evaluate_full(
        self, obs: Obs, actions: torch.Tensor, samples: Sequence[Any] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`evaluate_actions` plus the log-probabilities of every action, (B, A).
        ``samples``: what a generating policy wrote at rollout time (:class:`Decision`),
        whose log-probabilities it returns; the other policies ignore it."""
        logits, values = self.policy(obs)
        dist = Categorical(logits=logits.float())
        actions = actions.to(logits.device)
        return dist.log_prob(actions), dist.entropy(), values.float(), dist.logits

    @torch.no_grad()
    def action_probs(self, obs: Obs) -> torch.Tensor:
        """The policy's action probabilities, (B, A)."""
        logits, _ = self.policy(obs)
        return torch.softmax(logits.float(), dim=-1)

    @torch.no_grad()
    def inspect(self, obs: Obs) -> Inspection:
        """:meth:`action_probs` from the same forward, with what the viewer shows beside it:
        values, scores, prompts and the images as the model received them."""
        logits, values = self.policy(obs)
        logits = logits.float()
        texts = [str(t) for t in obs["text"]]
        return Inspection(
            probs=torch.softmax(logits, dim=-1).cpu(),
            values=values.float().cpu() if self.has_value else None,
            scores=logits.cpu() if self.score_name else None,
            state_prompts=[self.state_prompt(t) for t in texts],
            model_prompts=[self.model_prompts(t) for t in texts],
            model_images=self.model_images(obs),
        )

    def state_prompt(self, text: str) -> str | None:
        """The state prompt the policy reads for description ``text`` (None: no text)."""
        return None

    def model_prompts(self, text: str) -> list[str] | None:
        """The model's full input text for ``text``, one per action (None: no text)."""
        return None

    def model_images(self, obs: Obs) -> list[np.ndarray | None]:
        """Each observation's image as the model received it, uint8 (h, w, 3), or None per
        observation where the model reads no image (the default)."""
        return [None] * len(obs["text"])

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
