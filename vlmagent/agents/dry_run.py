"""``--dry-run``: the VLM agent's parameter counts and estimated peak training memory,
from a model's config alone (nothing downloaded, no weights allocated)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import torch

from vlmagent.agents.config import VLMConfig
from vlmagent.agents.heads import (
    POLICY_HEAD_TENSORS,
    VALUE_HEAD_TENSORS,
    policy_head_parameters,
    value_head_parameters,
)
from vlmagent.errors import VlmAgentError
from vlmagent.prompts import PromptBuilder
from vlmagent.scoring import ActionScorer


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
    parameter counts (the policy has no per-action weights) except the policy head's
    (``--policy-head``: one output per action).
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
        # The critic's own adapters (critic adapter) are a second set of the same shape.
        copies = 2 if cfg.critic == "adapter" else 1
        lora = copies * count_lora_parameters(peft_model)
        lora_tensors = copies * len(lora_parameters(peft_model))
    from vlmagent.models.families import text_config, text_hidden_size
    from vlmagent.scoring import value_input_size

    text_cfg = text_config(config)
    hidden = text_hidden_size(config)
    value = value_head_parameters(value_input_size(hidden, cfg.value_input))
    head = policy_head_parameters(hidden, num_actions) if cfg.policy_head else 0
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
        "total_params": base_params + lora + value + head,
        "trainable_params": lora + value + head,
        "lora_params": lora,
        "value_head_params": value,
        "policy_head_params": head,
        "weight_bytes": base_bytes + 4 * (lora + value + head),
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
        **memory.optimizer_terms(lora + value + head, lora_tensors + VALUE_HEAD_TENSORS
                                 + (POLICY_HEAD_TENSORS if cfg.policy_head else 0)),
        **terms,
    }
    report["activation_bytes"] = sum(report[k] for k in memory.ACTIVATION_KEYS)
    report["peak_train_bytes"] = memory.peak_train_bytes(report)
    report["memory_exact"] = "weight_bytes grad_bytes optimizer_bytes"
    report["memory_estimated"] = "activation_bytes logit_bytes logit_transient_bytes"
    return report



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
