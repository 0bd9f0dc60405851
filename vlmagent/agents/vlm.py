"""The VLM policy: softmax over actions of each action prompt's log-likelihood (Eq. 1).

``policy(obs)`` returns the action log-likelihoods (after ``action_norm``) as the
logits, and the value head's estimate. Departures from a textbook actor-critic:

- The actor is a frozen (optionally 4-bit) VLM with LoRA adapters; the critic is an
  fp32 MLP (hidden -> 1024 -> 512 -> 1) on the hidden state of the state prompt's last
  token, taken from the same forward pass as the scores (see :mod:`vlmagent.scoring`).
  The value loss trains the adapters too (a shared trunk, as CleanRL's Atari agent).
  With ``critic="adapter"`` the critic has adapters of its own instead: a second forward
  of the same rows through them (:meth:`VLMAgent.critic_input`), so the value loss never
  reaches the policy's adapters.
- The base model always stays in eval mode, even under ``agent.train()``: dropout in
  a pretrained model would make the rollout's and the update's log-probabilities
  differ for no reason. LoRA dropout defaults to 0. The 4-bit CPU trap (zero LoRA
  gradients after an eval-mode no-grad forward) is defused at load time instead
  (:func:`vlmagent.models.quant.defuse_cpu_4bit`), and a test checks it.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from vlmagent.agents.base import Agent, Obs
from vlmagent.agents.config import VLMConfig
from vlmagent.agents.heads import (
    POLICY_HEAD_FILE,
    VALUE_HEAD_FILE,
    PolicyHead,
    ValueHead,
    policy_logits,
)
from vlmagent.errors import VlmAgentError
from vlmagent.models.loading import LoadedModel, load_model, model_fingerprint
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer, EncodedStates, merge_encoded

#: States whose encodings the agent keeps (two PPO rollouts of the paper's 4 x 128).
ENCODE_CACHE_SIZE = 1024
#: What the policy's logits are, per ``action_norm``.
SCORE_NAMES = {"sum": "log-likelihood (Eq. 1)", "token": "log-likelihood per token",
               "word": "log-likelihood per word"}


def pixels_to_image(pixel_values: torch.Tensor, image_processor: Any) -> np.ndarray | None:
    """One state's ``pixel_values`` back to the uint8 (h, w, 3) picture the vision tower
    reads: the processor's normalization and rescaling undone, nothing else.

    Tiled inputs (Idefics2/3, SmolVLM: (tiles, 3, h, w)) show their last tile, the whole
    image downscaled; inputs that are not channel-first pictures (Qwen2-VL's flattened
    patches) give None.
    """
    pv = pixel_values.detach().float().cpu()
    if pv.ndim < 3 or pv.shape[-3] != 3:
        return None
    x = pv.reshape(-1, *pv.shape[-3:])[-1]  # (3, h, w)
    if getattr(image_processor, "do_normalize", False):
        mean = torch.as_tensor(image_processor.image_mean, dtype=torch.float32).view(-1, 1, 1)
        std = torch.as_tensor(image_processor.image_std, dtype=torch.float32).view(-1, 1, 1)
        x = x * std + mean
    scale = (float(getattr(image_processor, "rescale_factor", 1 / 255))
             if getattr(image_processor, "do_rescale", True) else 1 / 255)
    x = (x / scale).round().clamp(0, 255).to(torch.uint8)
    return x.permute(1, 2, 0).numpy()


class VLMAgent(Agent):
    """A VLM with LoRA adapters and a value head, behind the one agent interface."""

    kind = "vlm"

    def __init__(self, loaded: LoadedModel, action_names: Sequence[str], cfg: VLMConfig,
                 *, seed: int = 0) -> None:
        from vlmagent.models.lora import apply_lora

        super().__init__(action_names)
        if not self.action_names:
            raise VlmAgentError("a VLM agent needs at least one action")
        if (cfg.policy == "generate") != self.generates:
            raise VlmAgentError(f"policy {cfg.policy!r} is not {type(self).__name__}'s; build "
                                "the agent with vlmagent.agents.make_agent")
        self.cfg = cfg
        self.family = loaded.family
        self.source = loaded.source
        self.loaded = loaded
        self.peft_model = apply_lora(
            loaded.model, loaded.family, r=cfg.lora_r, alpha=cfg.lora_alpha,
            dropout=cfg.lora_dropout, targets=cfg.lora_targets, layers=cfg.lora_layers,
        )
        if cfg.critic == "adapter":  # before the scorer: the frozen layers are below both
            from vlmagent.models.lora import add_critic_adapter

            add_critic_adapter(self.peft_model, self._shipped_critic(loaded.source))
        self.prompts = PromptBuilder(
            loaded.processor, loaded.family, state_template=cfg.state_template,
            action_template=cfg.action_template, use_image=cfg.use_image,
            use_text=cfg.use_text,
        )
        self.scorer = ActionScorer(
            self.peft_model, loaded.processor, loaded.family, self.prompts,
            mode=cfg.scoring, action_norm=cfg.action_norm, value_input=cfg.value_input,
            keep_lower=True,
        )
        # The value head's init does not depend on what ran before in the process.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.value_head = ValueHead(self.scorer.value_size)
            self.policy_head = (PolicyHead(self.scorer.hidden_size, len(self.action_names))
                                if cfg.policy_head else None)
        self.value_head_source = (self._load_shipped_critic(loaded.source)
                                  if cfg.critic == "adapter"
                                  else self._load_shipped_value_head(loaded.source))
        self.value_head.to(loaded.device)
        if self.policy_head is not None:
            self.policy_head.to(loaded.device)
        self._head_on = True
        self.peft_model.eval()
        self._encodings: OrderedDict[bytes, EncodedStates] = OrderedDict()
        self.encode_cache_size = ENCODE_CACHE_SIZE

    def _load_shipped_value_head(self, source: str) -> str | None:
        """A value head pretrained with the model (``value_head.safetensors`` beside its
        weights, as the bundled model has) replaces the random one, so training starts
        with a critic that ranks states; only for the input it was trained on (``last``).
        Returns its path, or None."""
        path = Path(source) / VALUE_HEAD_FILE
        if (not self.cfg.pretrained_value_head or self.cfg.value_input != "last"
                or not path.is_file()):
            return None
        from safetensors.torch import load_file

        state = load_file(str(path))
        try:
            self.value_head.load_state_dict(state)
        except RuntimeError as err:
            raise VlmAgentError(f"{path} does not fit this model's value head: "
                                f"{str(err).splitlines()[0]}") from None
        return str(path)

    def _shipped_critic(self, source: str) -> Path | None:
        """The critic pretrained with the model (``critic/`` beside its weights: adapters,
        their config and the value head), when it has one and ``pretrained_value_head`` is
        on; its adapters keep their own modules and rank."""
        from vlmagent.models.lora import CRITIC

        path = Path(source) / CRITIC
        if not self.cfg.pretrained_value_head or not (path / VALUE_HEAD_FILE).is_file():
            return None
        return path

    def _load_shipped_critic(self, source: str) -> str | None:
        """The shipped critic's weights (:meth:`_shipped_critic`) into the critic's
        adapters and the value head. Returns its path, or None."""
        from vlmagent.models.lora import CRITIC, load_adapter

        path = self._shipped_critic(source)
        if path is None:
            return None
        from safetensors.torch import load_file

        load_adapter(self.peft_model, path, CRITIC)
        try:  # a value head of another width, or a truncated file
            self.value_head.load_state_dict(load_file(str(path / VALUE_HEAD_FILE)))
        except Exception as err:
            raise VlmAgentError(f"{path / VALUE_HEAD_FILE} does not fit this model's value "
                                f"head: {str(err).splitlines()[0]}") from None
        return str(path)

    @classmethod
    def from_config(cls, cfg: VLMConfig, action_names: Sequence[str], *, seed: int = 0
                    ) -> VLMAgent:
        """Load ``cfg.model`` and build the agent."""
        loaded = load_model(cfg.model, dtype=cfg.dtype, device=cfg.device,
                            quantize=cfg.quantize, trust_remote_code=cfg.trust_remote_code)
        return cls(loaded, action_names, cfg, seed=seed)

    @classmethod
    def from_description(cls, description: dict[str, Any]) -> VLMAgent:
        """Rebuild from :meth:`describe` output (a checkpoint's ``vlmagent.json``)."""
        if "config" not in description or "action_names" not in description:
            raise VlmAgentError("the VLM agent description lacks 'config' or 'action_names'")
        return cls.from_config(VLMConfig.from_dict(description["config"]),
                               description["action_names"])

    # ------------------------------------------------------------------ modes
    def train(self, mode: bool = True) -> VLMAgent:
        super().train(mode)
        self.peft_model.eval()  # see the module docstring
        return self

    @property
    def device(self) -> torch.device:
        return next(self.value_head.parameters()).device

    # ------------------------------------------------------------------ policy
    def action_prompts(self, text: str) -> list[str]:
        """The full text of each action's prompt for one description."""
        return [p.text for p in self.prompts.build(text, self.action_names)]

    def _encode(self, images: Any, texts: list[str]) -> EncodedStates:
        """Tokenized prompts and image inputs of a batch, from a cache of recent states.

        PPO scores every state twice (rollout, then update) and envs revisit states; the
        encoding (tokenizer + image processor) is a pure function of (image, text), so it
        is kept for the last ``ENCODE_CACHE_SIZE`` states instead of being redone; so is,
        with ``--lora-layers``, what the frozen layers below the adapters make of it
        (:class:`~vlmagent.scoring.LowerState`, filled in by :meth:`_score`).
        """
        return self._encode_keyed(images, texts)[0]

    def _encode_keyed(self, images: Any, texts: list[str]) -> tuple[EncodedStates, list[bytes]]:
        keys = []
        for b, text in enumerate(texts):
            h = hashlib.blake2b(text.encode(), digest_size=16)
            if images is not None:
                h.update(np.ascontiguousarray(images[b]).tobytes())
            keys.append(h.digest())
        missing = [b for b, k in enumerate(keys) if k not in self._encodings]
        if missing:
            sub = None if images is None else np.stack([np.asarray(images[b]) for b in missing])
            enc = self._encode_uncached(sub, [texts[b] for b in missing])
            for j, b in enumerate(missing):
                self._encodings[keys[b]] = enc.select(j)
        batch = merge_encoded([self._encodings[k] for k in keys])
        for k in keys:
            self._encodings.move_to_end(k)
        while len(self._encodings) > self.encode_cache_size:
            self._encodings.popitem(last=False)
        return batch, keys

    def _encode_uncached(self, images: Any, texts: list[str]) -> EncodedStates:
        """The encoding of a batch (what :meth:`_encode_keyed` keeps per state)."""
        return self.scorer.encode(images, texts, self.action_names)

    def _score(self, obs: Obs):
        return self._score_keeping(obs)[0]

    def _score_keeping(self, obs: Obs) -> tuple[Any, EncodedStates]:
        """The scores of ``obs`` and the batch's encoding."""
        texts = list(obs["text"])
        images = obs.get("image") if self.prompts.use_image else None
        if self.prompts.use_image and images is None:
            raise VlmAgentError("this agent uses images but the observation has none")
        enc, keys = self._encode_keyed(images, texts)
        out = self.scorer.score_encoded(enc)
        if out.lower is not None:
            for key, state in zip(keys, out.lower, strict=True):
                if key in self._encodings:
                    self._encodings[key].lower = [state]
        return out, enc

    @property
    def score_name(self) -> str:  # type: ignore[override]
        """The logits are each action prompt's log-likelihood, after ``action_norm``."""
        return SCORE_NAMES[self.cfg.action_norm]

    def state_prompt(self, text: str) -> str:
        return self.prompts.state_prompt(text)

    def model_prompts(self, text: str) -> list[str]:
        return self.action_prompts(text)

    def model_images(self, obs: Obs) -> list[np.ndarray | None]:
        """The images after the processor's resizing, from the encoding cache (a state just
        scored is not encoded again)."""
        texts = list(obs["text"])
        if not self.prompts.use_image or obs.get("image") is None:
            return [None] * len(texts)
        enc = self._encode(obs["image"], texts)
        if enc.image_inputs is None or "pixel_values" not in enc.image_inputs:
            return [None] * len(texts)
        ip = getattr(self.loaded.processor, "image_processor", None)
        pv = enc.image_inputs["pixel_values"]
        return [pixels_to_image(pv[b], ip) for b in range(len(texts))]

    def action_log_likelihoods(self, obs: Obs) -> torch.Tensor:
        """(B, A) float64 log-likelihood of each action prompt, after ``action_norm``."""
        return self._score(obs).log_likelihoods

    def policy(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        out, enc = self._score_keeping(obs)
        # fp32 logits like every other agent (the scores themselves are float64).
        logits = out.log_likelihoods.float()
        if self.policy_head is not None and self._head_on:
            logits = policy_logits(logits, self.policy_head(out.choice_hidden),
                                   float(self.cfg.prior_cutoff))
        return logits, self.value_head(self.critic_input(out, enc))

    def critic_input(self, out: Any, enc: EncodedStates) -> torch.Tensor:
        """The value head's input for the states ``enc`` the policy's forward ``out`` was
        of: that forward's (``critic shared``; detached with ``detach_value``), or a
        forward of the same rows through the critic's own adapters (``critic adapter``;
        the frozen layers below the adapters are not run again)."""
        if self.cfg.critic == "shared":
            return out.value_hidden.detach() if self.cfg.detach_value else out.value_hidden
        from vlmagent.models.lora import CRITIC, active_adapter

        if out.lower is not None:
            enc.lower = list(out.lower)
        with active_adapter(self.peft_model, CRITIC):
            return self.scorer.value_hidden(enc)

    @torch.no_grad()
    def value(self, obs: Obs) -> torch.Tensor:
        """(B,) V(s) alone: with the critic's own adapters, without the policy's forward."""
        if self.cfg.critic == "adapter":
            return self.critic_values(obs)
        return super().value(obs)

    def critic_values(self, obs: Obs) -> torch.Tensor:
        """(B,) V(s) from the critic's own adapters alone (``critic adapter``; grad mode is
        the caller's): no policy forward, what training the shipped critic runs."""
        if self.cfg.critic != "adapter":
            raise VlmAgentError("critic_values needs the critic's own adapters (critic "
                                "adapter)")
        from vlmagent.models.lora import CRITIC, active_adapter

        enc = self._encode(obs.get("image") if self.prompts.use_image else None,
                           list(obs["text"]))
        with active_adapter(self.peft_model, CRITIC):
            return self.value_head(self.scorer.value_hidden(enc))

    @contextlib.contextmanager
    def starting_policy(self) -> Any:
        """The zero-shot policy: the adapters disabled (they start at zero, ``B = 0``) and
        no policy head (nor its mixture)."""
        self._head_on = False
        try:
            with self.peft_model.disable_adapter():
                yield
        finally:
            self._head_on = True

    # ------------------------------------------------------------------ training
    def trainable_groups(self) -> dict[str, list[nn.Parameter]]:
        from vlmagent.models.lora import lora_parameters

        critic = self.cfg.critic == "adapter"
        groups = {"policy": lora_parameters(self.peft_model, "default" if critic else None)}
        if self.policy_head is not None:
            groups["head"] = list(self.policy_head.parameters())
        groups["value"] = list(self.value_head.parameters())
        if critic:
            from vlmagent.models.lora import CRITIC

            groups["value"] += lora_parameters(self.peft_model, CRITIC)
        return groups

    def save_weights(self, directory: Path) -> None:
        """peft adapter (``adapter_config.json`` + ``adapter_model.safetensors``) and
        ``value_head.safetensors``; with ``critic adapter`` the value head goes with the
        critic's adapters into ``critic/`` (a folder a model can ship as its critic)."""
        from safetensors.torch import save_file

        from vlmagent.models.lora import CRITIC, save_adapter

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_adapter(self.peft_model, directory)
        head_dir = directory
        if self.cfg.critic == "adapter":
            head_dir = directory / CRITIC
            save_adapter(self.peft_model, head_dir, CRITIC)
        state = {k: v.detach().cpu().contiguous() for k, v in self.value_head.state_dict().items()}
        save_file(state, str(head_dir / VALUE_HEAD_FILE))
        if self.policy_head is not None:
            state = {k: v.detach().cpu().contiguous()
                     for k, v in self.policy_head.state_dict().items()}
            save_file(state, str(directory / POLICY_HEAD_FILE))

    def load_weights(self, directory: Path) -> None:
        from safetensors.torch import load_file

        from vlmagent.models.lora import load_adapter

        directory = Path(directory)
        load_adapter(self.peft_model, directory)
        path = directory / VALUE_HEAD_FILE
        if self.cfg.critic == "adapter":
            from vlmagent.models.lora import CRITIC

            load_adapter(self.peft_model, directory / CRITIC, CRITIC)
            path = directory / CRITIC / VALUE_HEAD_FILE
        if not path.is_file():
            raise VlmAgentError(f"no value head in {directory} ({VALUE_HEAD_FILE} missing)")
        self.value_head.load_state_dict(load_file(str(path), device=str(self.device)))
        if self.policy_head is not None:
            path = directory / POLICY_HEAD_FILE
            if not path.is_file():
                raise VlmAgentError(f"no policy head in {directory} ({POLICY_HEAD_FILE} "
                                    "missing)")
            self.policy_head.load_state_dict(load_file(str(path), device=str(self.device)))

    def describe(self) -> dict[str, Any]:
        """Each setting once, under ``config`` (what :meth:`from_description` rebuilds
        from); beside it only what loading resolved (the model's path, family, device, ...).
        Older descriptions that also repeat the config keys at the top level load the
        same: only ``config`` is read."""
        return {
            "kind": self.kind,
            "action_names": self.action_names,
            "model": self.source,
            "model_fingerprint": model_fingerprint(self.source),
            "family": self.family.name,
            "config": asdict(self.cfg),
            "resolved": {"device": str(self.loaded.device), "dtype": str(self.loaded.dtype),
                         "quantize": self.loaded.quantize},
            "chat_template": self.prompts.describe()["chat_template"],
            "hidden_size": self.scorer.hidden_size,
        }
