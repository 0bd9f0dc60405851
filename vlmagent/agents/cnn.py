"""CleanRL's Nature-CNN actor-critic on the RGB observation (the text is ignored).

Departures from CleanRL's ``ppo_atari.py``: the input is one RGB frame (no frame stack,
no grey-scaling), resized to ``image_size`` (64 by default) with area averaging inside
the network, so any env image size works; the flattened size follows from the image
size instead of being fixed at 7x7x64. Layer init is CleanRL's: orthogonal with gain
sqrt(2) and zero bias, 0.01 for the actor head, 1 for the critic head.

Every parameter trains (the paper's code left the actor head out of the optimizer).
Optimizer groups: "policy" = the shared trunk and the actor head, "value" = the critic
head. The trunk sits in "policy" because the policy is what it is for; it still gets the
value loss's gradient through the shared features, at the policy learning rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from vlmagent.agents.base import Agent, Obs
from vlmagent.agents.config import CNNConfig
from vlmagent.errors import VlmAgentError

WEIGHTS_FILE = "model.safetensors"


def layer_init(
    layer: nn.Module, std: float = float(np.sqrt(2)), bias_const: float = 0.0
) -> nn.Module:
    """CleanRL's init: orthogonal weights with gain ``std``, constant bias."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias_const)
    return layer


class CNNAgent(Agent):
    """Nature-CNN actor-critic over ``obs["image"]`` (uint8 (B, H, W, 3))."""

    kind = "cnn"

    def __init__(
        self,
        action_names: Sequence[str],
        image_size: int = CNNConfig.image_size,
        hidden_size: int = CNNConfig.hidden_size,
    ) -> None:
        super().__init__(action_names)
        if image_size < 36:
            # The three convolutions (8/4, 4/2, 3/1) need at least 36 pixels.
            raise VlmAgentError(f"CNN image size must be at least 36 pixels, not {image_size}")
        if hidden_size < 1:
            raise VlmAgentError(f"CNN hidden size must be positive, not {hidden_size}")
        self.image_size = int(image_size)
        self.hidden_size = int(hidden_size)
        convs = nn.Sequential(
            layer_init(nn.Conv2d(3, 32, 8, stride=4)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            flat = convs(torch.zeros(1, 3, self.image_size, self.image_size)).shape[1]
        self.network = nn.Sequential(
            convs, layer_init(nn.Linear(flat, self.hidden_size)), nn.ReLU()
        )
        self.actor = layer_init(nn.Linear(self.hidden_size, self.num_actions), std=0.01)
        self.critic = layer_init(nn.Linear(self.hidden_size, 1), std=1.0)

    def _pixels(self, obs: Obs) -> torch.Tensor:
        image = obs["image"]
        x = torch.as_tensor(np.asarray(image), device=self.device)  # (B, H, W, 3) uint8
        x = x.permute(0, 3, 1, 2).float() / 255.0  # (B, 3, H, W)
        if x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="area")
        return x

    def policy(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        hidden = self.network(self._pixels(obs))  # (B, hidden)
        return self.actor(hidden), self.critic(hidden).squeeze(-1)  # (B, A), (B,)

    def model_images(self, obs: Obs) -> list[np.ndarray | None]:
        """The frames the network reads (area-resized to ``image_size``), as uint8."""
        x = self._pixels(obs)  # (B, 3, S, S) in [0, 1]
        frames = (x * 255.0).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
        return list(frames.cpu().numpy())

    def trainable_groups(self) -> dict[str, list[nn.Parameter]]:
        return {
            "policy": [*self.network.parameters(), *self.actor.parameters()],
            "value": list(self.critic.parameters()),
        }

    def save_weights(self, directory: Path) -> None:
        from safetensors.torch import save_file

        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(Path(directory) / WEIGHTS_FILE))

    def load_weights(self, directory: Path) -> None:
        from safetensors.torch import load_file

        path = Path(directory) / WEIGHTS_FILE
        if not path.is_file():
            raise VlmAgentError(f"missing CNN weights file {path}")
        try:
            state = load_file(str(path), device=str(self.device))
            self.load_state_dict(state)
        except (RuntimeError, OSError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise VlmAgentError(f"cannot load CNN weights from {path}: {first}") from None

    def describe(self) -> dict[str, Any]:
        return {
            **super().describe(),
            "image_size": self.image_size,
            "hidden_size": self.hidden_size,
        }

    @classmethod
    def from_description(cls, description: dict[str, Any], *, seed: int = 0) -> CNNAgent:
        """Rebuild (untrained) from :meth:`describe`'s dict. ``seed`` is not used: the
        initial weights follow the global RNG (:func:`vlmagent.agents.build_agent` seeds it)."""
        return cls(
            description["action_names"],
            image_size=int(description.get("image_size", CNNConfig.image_size)),
            hidden_size=int(description.get("hidden_size", CNNConfig.hidden_size)),
        )
