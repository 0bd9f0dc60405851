"""The generating policy (``--policy generate``): the sampler's transform, the sampler's
log-probabilities against teacher forcing (fp32, every tiny family), the reasoning weight,
invalid steps, and training, checkpointing, resuming and evaluating with it."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from vlmagent.agents import make_agent
from vlmagent.answers import parse_answer
from vlmagent.checkpoint import rebuild_agent
from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import evaluate
from vlmagent.generation import reasoning_length, warp
from vlmagent.ppo.config import preset
from vlmagent.ppo.trainer import TIMING_KEYS, resume, train
from vlmagent.seeding import seed_everything

FAMILIES = ["idefics", "idefics2", "idefics3", "smolvlm", "llava", "llama", "qwen2_vl",
            "qwen2_5_vl", "qwen3_vl", "gemma3"]
ENV = "MiniGrid-Empty-5x5-v0"
OPTIONS = {"image_size": 32}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test and module fixture of this file runs on one torch thread."""


def agent_for(model_dir, **kw):
    seed_everything(0)
    options = {"max_new_tokens": 6, "lora_r": 4, "dtype": "fp32", **kw}
    return make_agent("vlm", env=ENV, env_options=OPTIONS, model=str(model_dir),
                      policy="generate", **options)


def observations(n=3):
    from vlmagent.envs import make_vec_env

    envs = make_vec_env(ENV, n, **OPTIONS)
    obs, _ = envs.reset(seed=list(range(40, 40 + n)))
    # Descriptions of different lengths: the prompts are padded differently.
    obs["text"] = [t + " x" * i for i, t in enumerate(obs["text"])]
    return obs


def config(**kw):
    base = replace(preset("default", "vlm"), num_envs=2, num_steps=2, total_steps=8,
                   num_minibatches=2, lr=1e-2, value_lr=1e-2, seed=5)
    return replace(base, **kw)


# --------------------------------------------------------------------------- the transform
def test_warp_is_temperature_then_the_smallest_nucleus_that_reaches_top_p():
    logits = torch.tensor([[2.0, 1.0, 0.5, -1.0, 0.0]])
    torch.testing.assert_close(warp(logits), logits.log_softmax(-1))
    torch.testing.assert_close(warp(logits, temperature=2.0), (logits / 2).log_softmax(-1))
    p = logits.softmax(-1)[0]  # 0.53, 0.20, 0.12, 0.03, 0.07 (rounded)
    order = p.argsort(descending=True)
    for top_p in (0.3, 0.6, 0.8, 0.95, 0.999):
        # Reference: add tokens from the most likely until their mass reaches top_p.
        keep, mass = [], 0.0
        for i in order.tolist():
            keep.append(i)
            mass += float(p[i])
            if mass >= top_p:
                break
        out = warp(logits, top_p=top_p)[0]
        assert sorted(torch.isfinite(out).nonzero().flatten().tolist()) == sorted(keep)
        torch.testing.assert_close(out[keep].exp(), p[keep] / p[keep].sum())
    banned = warp(logits, banned=[0, 3])[0]
    assert torch.isinf(banned[[0, 3]]).all()
    torch.testing.assert_close(banned.exp().sum(), torch.tensor(1.0))


def test_the_reasoning_is_every_token_before_the_answer_tag(loaded):
    tok = loaded("llama").processor
    tok = getattr(tok, "tokenizer", tok)
    for text in ["<think>go on</think><answer>move forward</answer>", "no tags at all",
                 "<answer>pick up</answer>"]:
        ids = tok(text, add_special_tokens=False)["input_ids"]
        n = reasoning_length(tok, ids)
        head = tok.decode(ids[:n])
        assert "<answer>" not in head
        if "<answer>" in text:
            assert "<answer>" in tok.decode(ids[:n + len(tok("<answer>",
                                                           add_special_tokens=False)["input_ids"])])
            assert text.startswith(head)
        else:
            assert n == len(ids)


# --------------------------------------------------------------------------- every family
@pytest.mark.parametrize("family", FAMILIES)
def test_the_sampler_and_teacher_forcing_agree_in_fp32(tiny_model_dir, family):
    """What the update trains is what the sampler drew: the sampler's log-probabilities
    (generate, KV cache, left padding) equal the teacher-forced ones (the packed forward,
    no cache), with temperature and top-p; batched over differently long prompts."""
    agent = agent_for(tiny_model_dir(family), temperature=0.7, top_p=0.9, max_new_tokens=8)
    obs = observations()
    torch.manual_seed(3)
    d = agent.decide(obs)
    sampled = torch.tensor([s.sampler_logprob for s in d.samples], dtype=torch.float64)
    torch.testing.assert_close(d.logprobs.double(), sampled, atol=1e-4, rtol=0)
    assert all(len(s.tokens) >= 1 for s in d.samples)
    # Under grad, as the update computes them.
    lp, entropy, values = agent.evaluate_full(obs, d.actions, d.samples)[:3]
    assert lp.requires_grad
    torch.testing.assert_close(lp.detach().double(), sampled, atol=1e-4, rtol=0)
    torch.testing.assert_close(values.detach(), d.values, atol=1e-5, rtol=0)
    assert (entropy > 0).all()
    banned = set(agent.banned)
    assert bool(banned) == agent.family.is_vlm  # the image placeholders
    assert not any(t in banned for s in d.samples for t in s.tokens)
    for s in d.samples:  # parsed and acted on, valid or not
        assert s.parsed == parse_answer(s.text, agent.action_names)
        assert s.action == (s.parsed.action if s.valid else agent.fallback)


@pytest.mark.parametrize("family", ["llama", "qwen2_5_vl"])
def test_teacher_forcing_equals_the_reference_full_forward(tiny_model_dir, family):
    """The packed teacher-forced forward against one plain forward per sequence (the
    scorer's reference path), on a written answer of the format."""
    agent = agent_for(tiny_model_dir(family))
    obs = observations(2)
    tok = agent.scorer.tokenizer
    ids = tok("<think>the goal is ahead</think><answer>move forward</answer>",
              add_special_tokens=False)["input_ids"]
    enc = agent._encode_prompts(obs)
    full = agent.scorer.with_continuations(enc, [ids, ids[:5]])
    lp, _, out = agent.scorer.continuation_logprobs(full, lambda x: x.log_softmax(-1))
    agent.scorer.mode = "full"
    reference = agent.scorer.score_encoded(full)
    agent.scorer.mode = "prefix"
    torch.testing.assert_close(out.log_likelihoods.double(), reference.log_likelihoods,
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(out.value_hidden, reference.value_hidden, atol=1e-4, rtol=0)
    assert lp.shape == (len(ids) + 5,)


def test_the_reasoning_weight_scales_the_reasoning_tokens_only(tiny_model_dir):
    obs = observations(1)
    weights = {}
    for w in (0.0, 0.5, 1.0):
        agent = agent_for(tiny_model_dir("llama"), reasoning_weight=w)
        tok = agent.scorer.tokenizer
        ids = tuple(tok("<think>the goal is ahead</think><answer>move forward</answer>",
                        add_special_tokens=False)["input_ids"])
        sample = agent._read(ids, torch.zeros(len(ids)))
        assert 0 < sample.reasoning_tokens < len(ids) and sample.valid
        with torch.no_grad():
            weights[w] = float(agent.sequence_logprobs(obs, [sample])[0][0])
    assert weights[0.5] == pytest.approx((weights[0.0] + weights[1.0]) / 2, abs=1e-4)
    assert weights[0.0] > weights[1.0]  # fewer (negative) terms


# --------------------------------------------------------------------------- invalid steps
def test_invalid_steps_take_the_fallback_and_pay_the_penalty(tiny_model_dir):
    from vlmagent.envs import make_vec_env
    from vlmagent.ppo.rollout import EnvRunner, collect_rollout

    agent = agent_for(tiny_model_dir("llama"), fallback_action="Move forward")
    assert agent.fallback == agent.action_names.index("move forward")
    runner = EnvRunner(make_vec_env(ENV, 2, **OPTIONS), [1, 2])
    plain = EnvRunner(make_vec_env(ENV, 2, **OPTIONS), [1, 2])
    torch.manual_seed(0)
    rollout = collect_rollout(agent, runner, 3, invalid_penalty=0.25)
    assert rollout.invalid is not None and rollout.invalid.all()  # random weights
    assert rollout.invalid_share == 1.0
    assert (rollout.actions == agent.fallback).all()
    assert rollout.action_log_probs is None
    for t in range(3):
        reward, *_ = plain.step(rollout.actions[t].numpy())
        torch.testing.assert_close(rollout.rewards[t], torch.as_tensor(reward).float() - 0.25)
    with pytest.raises(VlmAgentError, match="fallback action"):
        agent_for(tiny_model_dir("llama"), fallback_action="jump")


def test_a_written_valid_answer_is_the_action_taken(tiny_model_dir):
    """Reading a written output: decoded, parsed, the named action taken; the reasoning is
    the tokens before <answer>; the sampler's log-probability is the weighted sum."""
    agent = agent_for(tiny_model_dir("llama"), reasoning_weight=0.5,
                      fallback_action="move left")
    tok = agent.scorer.tokenizer
    for text, action, valid in [
            ("<think>ahead</think><answer> Move  Forward</answer>", "move forward", True),
            ("<think>move forward</think>", "move left", False),
            ("<answer>jump</answer>", "move left", False)]:
        ids = tuple(tok(text, add_special_tokens=False)["input_ids"])
        sample = agent._read(ids, torch.full((len(ids),), -1.0))
        assert sample.text == text and sample.valid == valid
        assert sample.action == agent.action_names.index(action)
        r = sample.reasoning_tokens
        assert tok.decode(list(ids[:r])) == text.split("<answer>")[0]
        assert sample.sampler_logprob == pytest.approx(-(0.5 * r + (len(ids) - r)))


def test_kl_settings_that_need_every_actions_probability_are_refused(tiny_model_dir, tmp_path):
    agent = agent_for(tiny_model_dir("llama"))
    for kw in ({"kl_coef": 0.1}, {"max_kl": 0.5}):
        with pytest.raises(VlmAgentError, match="generating policy"):
            train(agent, ENV, config(**kw), tmp_path / str(kw), env_options=OPTIONS)


# --------------------------------------------------------------------------- train, resume, eval
def _lines(run):
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING_KEYS}
            for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.slow
@pytest.mark.parametrize("family", FAMILIES)
def test_every_family_trains_checkpoints_and_evaluates_with_the_generating_policy(
        tiny_model_dir, family, tmp_path):
    agent = agent_for(tiny_model_dir(family), max_new_tokens=3)
    before = {k: v.clone() for k, v in agent.peft_model.named_parameters() if v.requires_grad}
    result = train(agent, ENV, config(total_steps=4, num_minibatches=1, invalid_penalty=0.1),
                   tmp_path / "run", env_options=OPTIONS)
    line = _lines(tmp_path / "run")[-1]
    assert line["invalid_share"] == 1.0 and np.isfinite(line["policy_loss"])
    assert line["kl"] is None  # not measured: no per-action distribution
    moved = [k for k, v in agent.peft_model.named_parameters()
             if v.requires_grad and not torch.equal(v, before[k])]
    assert moved
    again = rebuild_agent(result.checkpoint)
    assert again.generates and again.cfg.max_new_tokens == 3
    obs = observations(2)
    torch.manual_seed(1)
    a = agent.decide(obs)
    torch.manual_seed(1)
    b = again.decide(obs)
    assert [s.tokens for s in a.samples] == [s.tokens for s in b.samples]
    torch.testing.assert_close(a.logprobs, b.logprobs)
    stats = evaluate(again, ENV, episodes=2, env_options=OPTIONS, num_envs=2, record=1)
    assert stats.invalid_share == 1.0 and stats.invalid == stats.lengths
    step = stats.records[0].steps[0]
    assert step.probs is None and step.answer != "valid" and step.generated is not None
    resumed = resume(tmp_path / "run", total_steps=8)  # one more update from the checkpoint
    assert resumed.global_step == 8 and len(_lines(tmp_path / "run")) == 2


def test_generating_resume_after_ctrl_c_is_exact(tiny_model_dir, tmp_path):
    model = tiny_model_dir("idefics")
    cfg = config(total_steps=8, num_minibatches=1)
    train(agent_for(model), ENV, cfg, tmp_path / "ref", env_options=OPTIONS)

    def stop(metrics):
        if metrics["update"] == 1:
            raise KeyboardInterrupt

    stopped = train(agent_for(model), ENV, cfg, tmp_path / "run", env_options=OPTIONS,
                    on_update=stop)
    assert stopped.interrupted and stopped.global_step == 4
    resume(tmp_path / "run")
    assert _lines(tmp_path / "run") == _lines(tmp_path / "ref")


def test_group_estimators_train_the_generating_policy(tiny_model_dir, tmp_path):
    agent = agent_for(tiny_model_dir("llama"), max_new_tokens=2)
    cfg = config(advantage="grpo", group_size=2, total_steps=4, num_minibatches=1,
                 invalid_penalty=0.5)
    train(agent, ENV, cfg, tmp_path / "run", env_options={**OPTIONS, "max_steps": 3})
    line = _lines(tmp_path / "run")[-1]
    assert line["invalid_share"] == 1.0


def test_evaluation_does_not_depend_on_batching_and_greedy_is_deterministic(tiny_model_dir):
    agent = agent_for(tiny_model_dir("llama"), max_new_tokens=3)
    one = evaluate(agent, ENV, episodes=3, env_options={**OPTIONS, "max_steps": 4}, num_envs=1,
                   record=3)
    three = evaluate(agent, ENV, episodes=3, env_options={**OPTIONS, "max_steps": 4},
                     num_envs=3, record=3)
    assert [[s.generated for s in r.steps] for r in one.records] == \
        [[s.generated for s in r.steps] for r in three.records]
    obs = observations(2)
    gens = [torch.Generator().manual_seed(0)] * 2
    first = agent.choose(obs, gens, greedy=True)
    second = agent.choose(obs, gens, greedy=True)
    assert [s.tokens for s in first.samples] == [s.tokens for s in second.samples]


# --------------------------------------------------------------------------- the commands
def test_the_commands_take_the_generating_policy_and_eval_keeps_it(tmp_path, monkeypatch):
    """zeroshot, train and eval with --policy generate on the bundled model: the results
    carry the policy and the invalid share, the checkpoint records the policy (eval uses it
    without being told), the table shows the invalid steps and the page the written text;
    compare labels the training curve and the evaluation apart from the scoring policy's,
    with their invalid shares; the default folders are the vlm-gen ones."""
    from typer.testing import CliRunner

    from vlmagent.cli import app

    runner = CliRunner()
    small = ["--env", "frozenlake", "--max-steps", "3", "--policy", "generate",
             "--max-new-tokens", "4"]
    res = runner.invoke(app, ["zeroshot", *small, "--episodes", "2", "--out",
                              str(tmp_path / "zs")])
    assert res.exit_code == 0, res.output
    assert "invalid" in res.output and "100%" in res.output  # the random-ish bundled model
    row = json.loads((tmp_path / "zs" / "result.json").read_text())
    assert row["policy"] == "generate" and 0 <= row["invalid_share"] <= 1
    assert len(row["invalid"]) == 2
    res = runner.invoke(app, ["train", *small, "--total-steps", "8", "--num-envs", "2",
                              "--num-steps", "2", "--num-minibatches", "1",
                              "--final-eval-episodes", "0", "--invalid-penalty", "0.1",
                              "--out", str(tmp_path / "run")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "run"), "--episodes", "1",
                              "--out", str(tmp_path / "ev"), "--html", str(tmp_path / "p.html")])
    assert res.exit_code == 0, res.output
    row = json.loads((tmp_path / "ev" / "result.json").read_text())
    assert row["policy"] == "generate" and "invalid_share" in row
    page = (tmp_path / "p.html").read_text()
    assert "Written output" in page and 'class="generated"' in page
    res = runner.invoke(app, ["compare", str(tmp_path / "run"), str(tmp_path / "ev"), "--out",
                              str(tmp_path / "fig.png"), "--json"])
    assert res.exit_code == 0, res.output
    rows = {r["label"]: r for r in json.loads(res.output.strip().splitlines()[-1])["table"]}
    assert set(rows) == {"VLM-gen-PPO", "VLM-gen-PPO (eval)"}
    assert all(r["invalid_share"] == 1.0 for r in rows.values())
    res = runner.invoke(app, ["zeroshot", *small, "--top-p", "0", "--episodes", "1"])
    assert res.exit_code != 0 and "top_p" in res.output and "Traceback" not in res.output
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["zeroshot", *small, "--episodes", "1"])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "runs" / "zeroshot" / "frozenlake-vlm-gen-seed0" / "result.json").is_file()


@pytest.mark.parametrize("processor_on_disk", [True, False])
def test_the_dry_run_counts_the_written_tokens(tiny_model_dir, tmp_path, processor_on_disk):
    """Each generated token is one more row token with its logits: the estimate grows with
    --max-new-tokens (exact with the processor on disk, estimated from a config alone)."""
    import shutil

    from vlmagent.agents.config import VLMConfig
    from vlmagent.agents.dry_run import dry_run_report

    model = tiny_model_dir("qwen2_5_vl")
    if not processor_on_disk:
        model = tmp_path / "only-config"
        model.mkdir()
        shutil.copy(tiny_model_dir("qwen2_5_vl") / "config.json", model / "config.json")
    reports = {n: dry_run_report(VLMConfig(model=str(model), policy="generate",
                                           max_new_tokens=n), 3, env=ENV, env_options=OPTIONS)
               for n in (16, 48)}
    score = dry_run_report(VLMConfig(model=str(model)), 3, env=ENV, env_options=OPTIONS)
    a, b = reports[16], reports[48]
    assert a["generated_tokens"] == 16 and a["scored_tokens"] == 16
    assert b["row_tokens"] - a["row_tokens"] == 32
    assert b["prefix_tokens"] == a["prefix_tokens"] > score["prefix_tokens"]  # the instruction
    assert b["logit_bytes"] > a["logit_bytes"] and b["peak_train_bytes"] > a["peak_train_bytes"]
    assert score["policy"] == "score" and score["generated_tokens"] == 0


def test_the_grid_runs_both_policies_on_the_same_episodes(tmp_path):
    from typer.testing import CliRunner

    from vlmagent.cli import app

    res = CliRunner().invoke(app, [
        "compare", "--env", "frozenlake", "--max-steps", "2", "--agents",
        "zeroshot,zeroshot-gen", "--seeds", "1", "--episodes", "2", "--out",
        str(tmp_path / "grid"), "--json"])
    assert res.exit_code == 0, res.output
    rows = {r["label"]: r for r in json.loads(res.output.strip().splitlines()[-1])["table"]}
    assert set(rows) == {"VLM zero-shot", "VLM-gen zero-shot"}
    assert rows["VLM zero-shot"]["invalid_share"] is None
    assert 0 <= rows["VLM-gen zero-shot"]["invalid_share"] <= 1
    score, gen = (json.loads((tmp_path / "grid" / "frozenlake" / f"{a}-seed1" /
                              "result.json").read_text()) for a in ("zeroshot", "zeroshot-gen"))
    assert score["seeds"] == gen["seeds"] and gen["policy"] == "generate"


def test_rows_that_stop_early_do_not_change_the_others_draws(tiny_model_dir):
    """Each episode's output depends on its own generator only, also when the rows of a
    batch end at different lengths (here: a random half of the vocabulary ends a row)."""
    agent = agent_for(tiny_model_dir("llama"), max_new_tokens=10)
    vocab = agent.scorer.hf_model.get_output_embeddings().weight.shape[0]
    agent.stop_ids = set(range(0, vocab, 3))
    options = {**OPTIONS, "max_steps": 3}
    one = evaluate(agent, ENV, episodes=3, env_options=options, num_envs=1, record=3)
    three = evaluate(agent, ENV, episodes=3, env_options=options, num_envs=3, record=3)
    written = [[s.generated for s in r.steps] for r in one.records]
    assert written == [[s.generated for s in r.steps] for r in three.records]
    lengths = {len(agent.scorer.tokenizer(t, add_special_tokens=False)["input_ids"])
               for r in written for t in r}
    assert len(lengths) > 1  # the rows did stop at different lengths


def test_a_row_ends_at_its_own_answer_close_not_at_the_prompts(loaded):
    from vlmagent.generation import StopAtEnd

    tok = loaded("llama").processor
    tok = getattr(tok, "tokenizer", tok)
    prompt = tok("answer inside <answer></answer>", add_special_tokens=False)["input_ids"]
    answer = tok("<answer>up</answer>", add_special_tokens=False)["input_ids"]
    ids = torch.tensor([prompt + answer])
    stop = StopAtEnd(tok, set(), len(prompt), 1)
    for n in range(1, len(answer) + 1):
        done = stop(ids[:, :len(prompt) + n], None)
        assert bool(done[0]) == (n == len(answer))
    assert stop.lengths == [len(answer)]


GENERATE_DDP = """
import hashlib, json, sys
from dataclasses import replace
from pathlib import Path
import torch
from vlmagent.agents import make_agent
from vlmagent.ppo.config import preset
from vlmagent.ppo.trainer import train
from vlmagent.ppo.distributed import make_accelerator
from vlmagent.seeding import seed_everything

out = Path(sys.argv[1])
acc = make_accelerator()
env, options = "MiniGrid-Empty-5x5-v0", {"image_size": 32}
seed_everything(100 + acc.process_index)  # different value heads: rank 0's must win
agent = make_agent("vlm", env=env, env_options=options, model=MODEL, policy="generate",
                   max_new_tokens=3, lora_r=4, dtype="fp32")
cfg = replace(preset("default", "vlm"), total_steps=16, num_envs=2, num_steps=2,
              num_minibatches=1, final_eval_episodes=0, invalid_penalty=0.1)
res = train(agent, env, cfg, out, env_options=options, accelerator=acc)
flat = torch.cat([p.detach().flatten() for p in agent.parameters() if p.requires_grad])
(out / f"rank{acc.process_index}.json").write_text(json.dumps({
    "final": hashlib.sha1(flat.numpy().tobytes()).hexdigest(), "step": res.global_step}))
"""


@pytest.mark.slow
def test_two_processes_train_one_generating_policy(tiny_model_dir, tmp_path, two_processes):
    out = tmp_path / "run"
    model = str(tiny_model_dir("llama"))
    two_processes(GENERATE_DDP.replace("MODEL", repr(model)), out)
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["final"] == ranks[1]["final"] and ranks[0]["step"] == 16
    lines = _lines(out)
    assert [m["global_step"] for m in lines] == [8, 16]
    assert all(m["invalid_share"] == 1.0 for m in lines)
