"""``--dry-run``'s peak training memory against what training really allocates, on the CPU.

Weights, gradients and Adam's state are exact: compared byte for byte with a real agent
after a backward and an optimizer step. The activations are an estimate: compared with
the bytes autograd really saves for backward during one minibatch's forward (measured
with ``torch.autograd.graph.saved_tensors_hooks``, each storage once, parameters left
out), within :data:`FACTOR` either way. Measured ratios estimate/measured: 0.86-1.00
(Idefics v1 and the llama-style LM, prefix and full scoring, fp32 and bf16, minibatches
of 4 and 16).
"""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from vlmagent.agents.dry_run import dry_run_report
from vlmagent.agents.vlm import VLMAgent, VLMConfig
from vlmagent.envs import action_names, make_env
from vlmagent.models.memory import ACTIVATION_KEYS, peak_train_bytes, saved_for_backward
from vlmagent.testing.observations import random_walk

ENV = "fetch"
#: How far the activation estimate may be from the measurement, either way.
FACTOR = 2.0


def _minibatch(n: int, seed: int = 0) -> dict:
    """``n`` observations of a short random walk (different prompts, as a real minibatch)."""
    return random_walk(ENV, n, seed)


def _agent(model_dir, **options) -> tuple[VLMAgent, VLMConfig]:
    cfg = VLMConfig(model=str(model_dir), **options)
    return VLMAgent.from_config(cfg, action_names(ENV)), cfg


def _nbytes(tensors) -> int:
    return sum(t.numel() * t.element_size() for t in tensors)


def test_weights_gradients_and_adam_state_are_exact(tiny_idefics_dir):
    agent, cfg = _agent(tiny_idefics_dir)
    report = dry_run_report(cfg, len(agent.action_names), env=ENV, minibatch_size=2)
    params = [*agent.peft_model.parameters(), *agent.value_head.parameters()]
    assert report["weight_bytes"] == _nbytes(params)
    groups = agent.trainable_groups()
    trainable = [p for g in groups.values() for p in g]
    assert report["trainable_params"] == sum(p.numel() for p in trainable)
    obs = _minibatch(2)
    logprob, _, value, _ = agent.evaluate_full(obs, torch.tensor([0, 3]))
    (logprob.sum() + value.sum()).backward()
    assert all(p.grad is not None for p in trainable)
    assert report["grad_bytes"] == _nbytes(p.grad for p in trainable)
    optimizer = torch.optim.Adam([{"params": g} for g in groups.values()], lr=1e-4)
    optimizer.step()
    state = [t for s in optimizer.state.values() for t in s.values() if torch.is_tensor(t)]
    assert report["optimizer_bytes"] == _nbytes(state)
    assert report["peak_train_bytes"] == peak_train_bytes(report)
    assert report["activation_bytes"] == sum(report[k] for k in ACTIVATION_KEYS)


CASES = [("idefics", "prefix", "fp32", 4, 0), ("idefics", "prefix", "bf16", 12, 0),
         ("idefics", "full", "fp32", 4, 0), ("llama", "prefix", "fp32", 12, 0),
         ("llama", "full", "bf16", 4, 0), ("llava", "prefix", "fp32", 4, 0),
         ("idefics", "prefix", "fp32", 12, 1), ("llava", "prefix", "fp32", 4, 1)]


@pytest.mark.parametrize(("family", "scoring", "dtype", "minibatch", "lora_layers"), CASES,
                         ids=["-".join(map(str, c[:4])) + (f"-top{c[4]}" if c[4] else "")
                              for c in CASES])
def test_activation_estimate_matches_what_autograd_saves(tiny_model_dir, family, scoring,
                                                         dtype, minibatch, lora_layers):
    agent, cfg = _agent(tiny_model_dir(family), scoring=scoring, dtype=dtype,
                        lora_layers=lora_layers)
    report = dry_run_report(cfg, len(agent.action_names), env=ENV, minibatch_size=minibatch)
    assert report["token_count"] == "tokenizer"
    assert report["minibatch_size"] == minibatch
    exclude = [*agent.peft_model.parameters(), *agent.peft_model.buffers(),
               *agent.value_head.parameters()]
    obs = _minibatch(minibatch)
    actions = torch.zeros(minibatch, dtype=torch.long)
    (logprob, _, value, _), measured = saved_for_backward(
        lambda: agent.evaluate_full(obs, actions), exclude)
    assert logprob.requires_grad and value.requires_grad
    estimate = report["activation_bytes"] + report["logit_bytes"]
    assert 1 / FACTOR < estimate / measured < FACTOR, (estimate, measured)


def test_the_row_tokens_are_those_scoring_packs(tiny_idefics_dir):
    agent, cfg = _agent(tiny_idefics_dir)
    env = make_env(ENV)
    obs, _ = env.reset(seed=0)
    env.close()
    enc = agent.scorer.encode(obs["image"][None], [obs["text"]], agent.action_names)
    report = dry_run_report(cfg, len(agent.action_names), env=ENV)
    from vlmagent.scoring import shared_prefix_length

    plen = shared_prefix_length(enc, 0)
    assert report["prefix_tokens"] == plen
    assert report["row_tokens"] == plen + sum(len(s) - plen for s in enc.seqs[0])
    assert report["scored_tokens"] == sum(e - s for s, e in zip(enc.act_start[0],
                                                                enc.act_end[0], strict=True))
    full = dry_run_report(VLMConfig(model=str(tiny_idefics_dir), scoring="full"), 5, env=ENV)
    assert full["row_tokens"] == sum(len(s) for s in enc.seqs[0])
    assert full["activation_bytes"] > 3 * report["activation_bytes"]  # 5 rows, not 1


@pytest.mark.parametrize("family", ["idefics", "llama"])
def test_a_config_only_directory_estimates_the_tokens(tmp_path, tiny_model_dir, family):
    only = tmp_path / f"{family}-config-only"
    only.mkdir()
    shutil.copy(tiny_model_dir(family) / "config.json", only / "config.json")
    cfg = VLMConfig(model=str(only))
    estimated = dry_run_report(cfg, 5, env=ENV)
    exact = dry_run_report(VLMConfig(model=str(tiny_model_dir(family))), 5, env=ENV)
    assert estimated["token_count"].startswith("estimate (4 chars/token)")
    for key in ("row_tokens", "scored_tokens", "activation_bytes"):
        assert 0.5 < estimated[key] / exact[key] < 2, key
    for key in ("weight_bytes", "grad_bytes", "optimizer_bytes"):
        assert estimated[key] == exact[key]
    # Default minibatch: the default VLM preset's 8 * 32 / 8.
    assert estimated["minibatch_size"] == 32
    json.dumps(estimated)  # the CLI's --json prints it


def test_idefics_9b_in_4bit_with_the_papers_minibatch(tmp_path):
    from test_models import IDEFICS_9B  # tests/ is on sys.path under pytest

    (tmp_path / "config.json").write_text(json.dumps(IDEFICS_9B))
    cfg = VLMConfig(model=str(tmp_path), quantize="4bit", dtype="bf16")
    small = dry_run_report(cfg, 5, env=ENV, minibatch_size=4)  # the paper's 4 x 128 / 128
    big = dry_run_report(cfg, 5, env=ENV, minibatch_size=8)
    for key in ACTIVATION_KEYS:
        assert abs(big[key] - 2 * small[key]) <= 2, key
    assert small["weight_bytes"] < small["peak_train_bytes"] < 2**30 * 24  # fits a 24 GB GPU
    assert small["activation_vision_bytes"] > 0  # LoRA reaches the vision tower by default
    lang = dry_run_report(VLMConfig(model=str(tmp_path), quantize="4bit", dtype="bf16",
                                    lora_targets="language"), 5, env=ENV, minibatch_size=4)
    assert lang["activation_vision_bytes"] == 0
    assert lang["activation_bytes"] < small["activation_bytes"]


def test_the_additional_vocabulary_is_in_the_logits(tmp_path):
    """Idefics v1's decoupled head (``Family.additional_vocab``) scores ``vocab_size +
    additional_vocab_size`` logits per action token."""
    from test_models import IDEFICS_9B  # tests/ is on sys.path under pytest
    from transformers import AutoConfig

    from vlmagent.models.memory import RowTokens, activation_estimate

    (tmp_path / "config.json").write_text(json.dumps(IDEFICS_9B))
    config = AutoConfig.from_pretrained(tmp_path)
    rows = RowTokens(100, [3, 4], [2, 3], 257, 64)
    terms = activation_estimate("idefics", config, rows, [], minibatch=2, dtype_bytes=2)
    vocab, hidden = 32000 + 2, 4096
    assert terms["logit_bytes"] == 2 * 5 * (vocab * 8 + hidden * 2)
    assert terms["logit_transient_bytes"] == 2 * 5 * vocab * 16
