"""The VLM policy: softmax over actions of each action prompt's log-likelihood (Eq. 1).

``policy(obs)`` returns the action log-likelihoods (after ``action_norm``) as the
logits, and the value head's estimate. Departures from a textbook actor-critic:

- The actor is a frozen (optionally 4-bit) VLM with LoRA adapters; the critic is an
  fp32 MLP (hidden -> 1024 -> 512 -> 1) on the hidden state of the state prompt's last
  token, taken from the same forward pass as the scores (see :mod:`vlmagent.scoring`).
  The value loss trains the adapters too (a shared trunk, as CleanRL's Atari agent).
- The base model always stays in eval mode, even under ``agent.train()``: dropout in
  a pretrained model would make the rollout's and the update's log-probabilities
  differ for no reason. LoRA dropout defaults to 0. The 4-bit CPU trap (zero LoRA
  gradients after an eval-mode no-grad forward) is defused at load time instead
  (:func:`vlmagent.models.quant.defuse_cpu_4bit`), and a test checks it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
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
from vlmagent.errors import VlmAgentError
from vlmagent.models.loading import LoadedModel, load_model
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer, EncodedStates, merge_encoded

VALUE_HEAD_FILE = "value_head.safetensors"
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
POLICY_HEAD_FILE = "policy_head.safetensors"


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


def mixed_logits(scores: torch.Tensor, head: torch.Tensor, mix: float, floor: float = 0.0
                 ) -> torch.Tensor:
    """The policy's logits (B, A) from the Eq. 1 scores and the head's logits (both (B, A)):
    ``scores + head`` (mix 0), else the log of the mixture
    ``(1 - mix) softmax(scores + head) + mix softmax(head)``: the head's own softmax keeps
    every action's probability at least ``mix / A`` at the start and gets the gradient of
    actions the scores make all but impossible (a prior that is wrong). ``floor`` > 0 first
    raises every score to at least the state's best minus ``floor``."""
    if floor > 0:
        scores = torch.maximum(scores, scores.max(-1, keepdim=True).values - floor)
    residual = scores + head
    if mix == 0:
        return residual
    return torch.logaddexp(math.log1p(-mix) + residual.log_softmax(-1),
                           math.log(mix) + head.log_softmax(-1))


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
        self.value_head_source = self._load_shipped_value_head(loaded.source)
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
        if self.cfg.value_input != "last" or not path.is_file():
            return None
        from safetensors.torch import load_file

        state = load_file(str(path))
        try:
            self.value_head.load_state_dict(state)
        except RuntimeError as err:
            raise VlmAgentError(f"{path} does not fit this model's value head: "
                                f"{str(err).splitlines()[0]}") from None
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
        return out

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
        out = self._score(obs)
        # fp32 logits like every other agent (the scores themselves are float64).
        logits = out.log_likelihoods.float()
        if self.policy_head is not None and self._head_on:
            logits = mixed_logits(logits, self.policy_head(out.choice_hidden),
                                  float(self.cfg.policy_mix), float(self.cfg.prior_floor))
        hidden = out.value_hidden.detach() if self.cfg.detach_value else out.value_hidden
        return logits, self.value_head(hidden)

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

        groups = {"policy": lora_parameters(self.peft_model)}
        if self.policy_head is not None:
            groups["head"] = list(self.policy_head.parameters())
        groups["value"] = list(self.value_head.parameters())
        return groups

    def save_weights(self, directory: Path) -> None:
        """peft adapter (``adapter_config.json`` + ``adapter_model.safetensors``) and
        ``value_head.safetensors``."""
        from safetensors.torch import save_file

        from vlmagent.models.lora import save_adapter

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        save_adapter(self.peft_model, directory)
        state = {k: v.detach().cpu().contiguous() for k, v in self.value_head.state_dict().items()}
        save_file(state, str(directory / VALUE_HEAD_FILE))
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
            "family": self.family.name,
            "config": asdict(self.cfg),
            "resolved": {"device": str(self.loaded.device), "dtype": str(self.loaded.dtype),
                         "quantize": self.loaded.quantize},
            "chat_template": self.prompts.describe()["chat_template"],
            "hidden_size": self.scorer.hidden_size,
        }


def dry_run_report(cfg: VLMConfig, num_actions: int, *, env: str = "fetch",
                   env_options: dict[str, Any] | None = None,
                   minibatch_size: int | None = None) -> dict[str, Any]:
    """Parameter counts and estimated peak training memory of the agent ``cfg`` describes,
    without weights.

    Works on a directory holding only ``config.json``: the model is built on the meta
    device (accelerate's ``init_empty_weights``), so nothing is downloaded or allocated.
    ``weight_bytes`` = base weights at the chosen quantization (see
    :func:`vlmagent.models.quant.weight_bytes`) + LoRA and value head in fp32.
    ``peak_train_bytes`` and its terms are :mod:`vlmagent.models.memory`'s model of one
    PPO minibatch's forward and backward on env ``env``'s first observation (its prompt;
    tokenized by the model's own processor when that is on disk, else estimated);
    ``minibatch_size`` defaults to the ``default`` VLM preset's
    ``num_envs * num_steps / num_minibatches``. ``num_actions`` does not change the
    parameter counts (the policy has no per-action weights).
    """
    from accelerate import init_empty_weights
    from transformers import AutoModelForCausalLM, AutoModelForImageTextToText

    from vlmagent.models import memory
    from vlmagent.models.families import family_for_model_type
    from vlmagent.models.loading import load_config
    from vlmagent.models.lora import apply_lora, count_lora_parameters, lora_parameters
    from vlmagent.models.quant import resolve_device, resolve_dtype, resolve_quantize, weight_bytes
    from vlmagent.ppo.config import preset

    config, source, _ = load_config(cfg.model, trust_remote_code=cfg.trust_remote_code)
    family = family_for_model_type(getattr(config, "model_type", None))
    dev = resolve_device(cfg.device) if cfg.device != "auto" else resolve_device("auto")
    dtype = resolve_dtype(cfg.dtype, dev)
    quant = resolve_quantize(cfg.quantize, dev)
    cls = AutoModelForImageTextToText if family.is_vlm else AutoModelForCausalLM
    with init_empty_weights():
        base = cls.from_config(config, trust_remote_code=cfg.trust_remote_code)
    # Built under init_empty_weights, tied input/output embeddings stay two tensors
    # (transformers 5.27; its patched register_parameter copies the shared one): tie them
    # outside it, as from_pretrained does, or a tied model (Qwen2.5-VL-3B, Gemma 3) counts
    # its embedding twice.
    base.tie_weights()
    with init_empty_weights():
        base_params = sum(p.numel() for p in base.parameters())
        base_bytes = weight_bytes(base, quant, dtype)
        peft_model = apply_lora(base, family, r=cfg.lora_r, alpha=cfg.lora_alpha,
                                dropout=cfg.lora_dropout, targets=cfg.lora_targets,
                                layers=cfg.lora_layers)
        lora = count_lora_parameters(peft_model)
        lora_tensors = len(lora_parameters(peft_model))
    from vlmagent.models.families import text_config, text_hidden_size
    from vlmagent.scoring import value_input_size

    text_cfg = text_config(config)
    hidden = text_hidden_size(config)
    value = value_head_parameters(value_input_size(hidden, cfg.value_input))
    if minibatch_size is None:
        ppo = preset("default", "vlm")
        minibatch_size = ppo.batch_size // ppo.num_minibatches
    if minibatch_size < 1:
        raise VlmAgentError(f"the minibatch size must be at least 1, not {minibatch_size}")
    rows = _dry_run_rows(cfg, config, family, peft_model, source, env, dict(env_options or {}))
    # 4-bit computes in bf16 (quantization_config); 8-bit in the load dtype.
    compute = torch.empty((), dtype=dtype).element_size()
    sliding = ("sliding_attention" in set(getattr(text_cfg, "layer_types", None) or ())
               and bool(getattr(text_cfg, "sliding_window", None)))
    from vlmagent.models.layers import adapter_start, decoder_layers

    hf = peft_model.get_base_model()
    start = adapter_start(hf, decoder_layers(hf)) if cfg.scoring == "prefix" else 0
    terms = memory.activation_estimate(
        family.name, config, rows, memory.lora_sites(peft_model), minibatch_size, compute,
        mode=cfg.scoring, sliding_window=sliding, from_layer=start,
    )
    report: dict[str, Any] = {
        "family": family.name,
        "model": source,
        "base_params": base_params,
        "total_params": base_params + lora + value,
        "trainable_params": lora + value,
        "lora_params": lora,
        "value_head_params": value,
        "weight_bytes": base_bytes + 4 * (lora + value),
        "quantize": quant,
        "dtype": str(dtype).replace("torch.", ""),
        "num_actions": num_actions,
        "scoring": cfg.scoring,
        "policy": cfg.policy,
        # The generating policy's rows: the prompt, then max_new_tokens written ones.
        "generated_tokens": int(cfg.max_new_tokens) if cfg.policy == "generate" else 0,
        "minibatch_size": minibatch_size,
        "row_tokens": rows.packed if cfg.scoring == "prefix" else sum(rows.full),
        "prefix_tokens": rows.prefix,
        "scored_tokens": sum(rows.scored),
        "token_count": rows.source,
        **memory.optimizer_terms(lora + value, lora_tensors + VALUE_HEAD_TENSORS),
        **terms,
    }
    report["activation_bytes"] = sum(report[k] for k in memory.ACTIVATION_KEYS)
    report["peak_train_bytes"] = memory.peak_train_bytes(report)
    report["memory_exact"] = "weight_bytes grad_bytes optimizer_bytes"
    report["memory_estimated"] = "activation_bytes logit_bytes logit_transient_bytes"
    return report


#: Parameter tensors of :class:`ValueHead` (three Linear layers' weights and biases).
VALUE_HEAD_TENSORS = 6


def _dry_run_rows(cfg: VLMConfig, config: Any, family: Any, peft_model: Any, source: str,
                  env: str, env_options: dict[str, Any]) -> Any:
    """Token counts of one state row for env ``env``'s first observation: exact from the
    model's processor when it is on disk (never downloaded), else estimated."""
    from vlmagent.envs import action_names, make_env
    from vlmagent.models import memory
    from vlmagent.models.loading import _load_processor

    actions = action_names(env, **env_options)
    image_size = int(env_options.get("image_size", 224))
    environment = make_env(env, **env_options)
    try:
        obs, _ = environment.reset(seed=0)
    finally:
        environment.close()
    use_image = bool(cfg.use_image and family.is_vlm)
    try:
        from transformers import AutoProcessor, AutoTokenizer

        auto = AutoProcessor if family.is_vlm else AutoTokenizer
        processor = _load_processor(auto, family, source, True, cfg.trust_remote_code)
    except (OSError, ValueError, KeyError, TypeError, ImportError, AttributeError):
        processor = None
    if processor is not None and hasattr(getattr(processor, "tokenizer", processor), "get_vocab"):
        prompts = PromptBuilder(processor, family, state_template=cfg.state_template,
                                action_template=cfg.action_template, use_image=cfg.use_image,
                                use_text=cfg.use_text)
        scorer = ActionScorer(peft_model, processor, family, prompts, mode=cfg.scoring)
        images = np.asarray(obs["image"])[None] if use_image else None
        if cfg.policy == "generate":
            gen = prompts.generation_prompt(obs["text"], actions, cfg.instruction)
            enc = scorer.encode_generation(images, [gen])
            enc = scorer.with_continuations(enc, [[0] * int(cfg.max_new_tokens)])
        else:
            enc = scorer.encode(images, [obs["text"]], actions)
        return memory.encoded_row_tokens(enc, family.name, config, image_size, use_image)
    state = (cfg.state_template.format(obs["text"]) if cfg.use_text
             else cfg.state_template.replace("{}", ""))
    if cfg.policy == "generate":
        # One continuation: the longest output the policy may write, every token scored.
        from vlmagent.answers import instruction

        rows = memory.estimate_row_tokens(
            family.name, config, f"{state} {instruction(actions, cfg.instruction)}", [""],
            ["x"], image_size, use_image)
        n = int(cfg.max_new_tokens)
        return dataclasses.replace(rows, continuations=[n], scored=[n])
    return memory.estimate_row_tokens(
        family.name, config, state, [cfg.action_template.format(a) for a in actions], actions,
        image_size, use_image,
    )
