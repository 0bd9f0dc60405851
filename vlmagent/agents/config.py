"""The agents' settings (VLM, CNN): a light module (no torch), so the CLI can show them.

Each field's docstring is its help; the CLI's options are generated from the fields
(:mod:`vlmagent.settings`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from vlmagent.answers import DEFAULT_INSTRUCTION
from vlmagent.errors import VlmAgentError
from vlmagent.prompts import DEFAULT_ACTION_TEMPLATE, DEFAULT_STATE_TEMPLATE
from vlmagent.settings import cli

#: The paper's model (``--model HuggingFaceM4/idefics-9b-instruct``).
PAPER_MODEL = "HuggingFaceM4/idefics-9b-instruct"
#: The default: the bundled, pretrained ``vlmagent-tiny`` (runs on a laptop CPU).
DEFAULT_MODEL = "tiny"
#: The VLM agent's policies: scoring every action (Eq. 1) or writing the action.
POLICIES = ("score", "generate")
#: Where the value head reads the state (``VLMConfig.critic``).
CRITICS = ("shared", "adapter")
#: Settings of the scoring policy alone (a generating policy has no fixed action scores).
SCORING_ONLY = ("policy_head", "prior_cutoff")


@dataclass
class VLMConfig:
    """Everything needed to build (and rebuild) a VLM agent."""

    model: str = field(default=DEFAULT_MODEL, metadata=cli("--model", "-m"))
    """Hugging Face hub id, local model directory, or ``tiny`` (the bundled model)."""
    scoring: str = "prefix"
    """``prefix`` (shared prefix, one packed forward per state; default) or ``full``
    (one forward per prompt)."""
    action_norm: str = "sum"
    """``sum`` (Eq. 1), ``token`` or ``word`` (divide by the action's token/word count)."""
    dtype: str = "auto"
    """``auto`` (bf16 on CUDA, fp32 on CPU), ``bf16``, ``fp16`` or ``fp32``."""
    device: str = "auto"
    """``auto`` (CUDA when available), ``cpu`` or ``cuda``."""
    quantize: str = "auto"
    """``auto`` (4bit on CUDA, none on CPU), ``4bit`` (NF4), ``8bit`` or ``none``."""
    lora_r: int = 64
    """LoRA rank (the paper's 64)."""
    lora_alpha: float = 16
    """LoRA scaling numerator (the paper's 16)."""
    lora_dropout: float = 0.0
    """LoRA dropout (the paper's 0)."""
    lora_targets: str = "q_proj,k_proj,v_proj"
    """Module names (comma-separated), a regex, or ``language`` (language model only)."""
    lora_layers: int = 0
    """Adapters only in the top K decoder layers of the language model (0: wherever
    ``lora_targets`` matches, the paper's). The frozen layers below then run once per
    state: their output is kept from the rollout and reused by the update."""
    use_image: bool = field(default=True, metadata=cli("--no-image", invert=True))
    """Give the model the image (off: the ablation that leaves the image out)."""
    use_text: bool = field(default=True, metadata=cli("--no-text", invert=True))
    """Give the model the description (off: the ablation that leaves the text out)."""
    state_template: str = DEFAULT_STATE_TEMPLATE
    """State prompt; ``{}`` is replaced by the environment's description."""
    action_template: str = DEFAULT_ACTION_TEMPLATE
    """Action prompt; ``{}`` is replaced by each action's name."""
    trust_remote_code: bool = field(default=False, metadata=cli(flag=True))
    """Allow custom modelling code from the hub (off unless asked)."""
    value_input: str = "last"
    """What the value head reads from the prefix pass: ``last`` (the hidden state of the
    state prompt's last token), ``mean`` (mean over the state prompt's tokens) or
    ``last+mean`` (both, concatenated)."""
    pretrained_value_head: bool = field(default=True,
                                        metadata=cli("--no-pretrained-value-head", invert=True))
    """Start the value head from the one shipped with the model (``value_head.safetensors``
    beside its weights, as the bundled model has: a critic that already ranks states);
    off, or a model without one: a fresh random head."""
    detach_value: bool = False
    """Train the value head on a detached hidden state, so the value loss does not move
    the LoRA adapters (only the policy loss does). For ``critic shared``; the critic's own
    adapters (``critic adapter``) always train with its head."""
    critic: str = "shared"
    """Where the value head reads the state: ``shared``, the hidden state of the policy's
    own forward; ``adapter``, a second forward of the same state prompt through LoRA
    adapters of the critic's own (same modules and rank as the policy's), so the value loss
    never moves the policy and the critic can still learn to read the state. It starts from
    the critic shipped with the model (``critic/`` in its folder: adapters and value head)
    when there is one. Costs one more forward of the adapted layers per state (the frozen
    layers below run once for both)."""
    policy_head: bool = False
    """A residual policy head: an MLP on the hidden state where the actions are predicted
    (the end of the action template) adds a logit per action to Eq. 1. Its last layer
    starts at zero, so the untrained policy is the zero-shot one; it lets PPO move the
    policy per state where the adapters alone move it little."""
    prior_cutoff: float = 0.0
    """With ``--policy-head``: an action whose Eq. 1 score is more than this many nats
    below the state's best is taken as unknown to the model, not judged by it (action texts
    the bundled model never saw score 12 to about 100 nats down; on the paper's envs none of
    its actions is ever 10 below: bench/priors.py), and scored as the state's average known
    action, so PPO tries and learns it; 0: off. A state with no unknown action is scored as
    without it; the starting (zero-shot) policy is Eq. 1 as it is."""
    policy: str = "score"
    """``score``: the softmax over each action's log-likelihood (Eq. 1, the paper's);
    ``generate``: the model writes ``<think>...</think><answer>ACTION</answer>`` and the
    action is read from the answer (:mod:`vlmagent.generation`)."""
    temperature: float = 1.0
    """``--policy generate``: the sampling temperature (the policy PPO trains is the
    tempered one)."""
    top_p: float = 1.0
    """``--policy generate``: nucleus sampling, the smallest set of most likely tokens
    whose probability reaches top-p (1: every token)."""
    max_new_tokens: int = 64
    """``--policy generate``: the most tokens written per step (an output cut off
    before ``</answer>`` is an invalid step)."""
    reasoning_weight: float = 1.0
    """``--policy generate``: the weight of the reasoning tokens (those before
    ``<answer>``) in a written sequence's log-probability (RL4VLM's lambda; 1: every
    token counts alike, 0: only the answer's tokens)."""
    fallback_action: str = ""
    """``--policy generate``: the action the env takes on an invalid step (no valid
    answer); empty: the env's first action."""
    instruction: str = DEFAULT_INSTRUCTION
    """``--policy generate``: the instruction after the state prompt; ``{actions}`` is
    replaced by the env's action names."""

    def __post_init__(self) -> None:
        if not math.isfinite(float(self.lora_alpha)) or self.lora_alpha <= 0:
            raise VlmAgentError(f"lora_alpha must be a positive number, not {self.lora_alpha}")
        if not 0 <= float(self.lora_dropout) < 1:
            raise VlmAgentError(f"lora_dropout must be in [0, 1), not {self.lora_dropout}")
        if int(self.lora_layers) < 0:
            raise VlmAgentError(f"lora_layers must not be negative, not {self.lora_layers}")
        if not math.isfinite(float(self.prior_cutoff)) or self.prior_cutoff < 0:
            raise VlmAgentError(f"prior_cutoff must be a number >= 0, not {self.prior_cutoff}")
        if float(self.prior_cutoff) > 0 and not self.policy_head:
            raise VlmAgentError("prior_cutoff needs the policy head (--policy-head)")
        if self.policy_head and self.policy == "generate":
            raise VlmAgentError("the policy head scores a fixed action set: it does not go "
                                "with --policy generate")
        if self.critic not in CRITICS:
            raise VlmAgentError(f"unknown critic {self.critic!r}; choose {', '.join(CRITICS)}")
        if self.policy not in POLICIES:
            raise VlmAgentError(f"unknown policy {self.policy!r}; choose {', '.join(POLICIES)}")
        if not math.isfinite(float(self.temperature)) or self.temperature <= 0:
            raise VlmAgentError(f"temperature must be a positive number, not {self.temperature}"
                                " (--greedy takes the most likely tokens)")
        if not 0 < float(self.top_p) <= 1:
            raise VlmAgentError(f"top_p must be in (0, 1], not {self.top_p}")
        if int(self.max_new_tokens) < 1:
            raise VlmAgentError(f"max_new_tokens must be at least 1, not {self.max_new_tokens}")
        if not math.isfinite(float(self.reasoning_weight)) or self.reasoning_weight < 0:
            raise VlmAgentError("reasoning_weight must be a number >= 0, not "
                                f"{self.reasoning_weight}")
        if "{actions}" not in self.instruction:
            raise VlmAgentError("the instruction must contain an {actions} field: "
                                f"{self.instruction!r}")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VLMConfig:
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in data.items() if k in known})


@dataclass(frozen=True)
class CNNConfig:
    """The CNN baseline's settings (:class:`vlmagent.agents.cnn.CNNAgent`)."""

    image_size: int = 64
    """Side of the network's input image (the observation is area-resized to it; at least
    36)."""
    hidden_size: int = 512
    """Width of the fully connected layer after the convolutions."""
