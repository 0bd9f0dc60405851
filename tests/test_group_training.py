"""PPO with the critic-free group estimators (``--advantage grpo|rloo|gigpo``): batches of
complete episodes in same-seed groups, exact resume, several processes, no critic work,
the guards (groups without signal dropped, no step on an update without signal), and the
one-line errors."""

import json
import shutil
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from vlmagent.agents.cnn import CNNAgent
from vlmagent.checkpoint import load_checkpoint, rebuild_agent
from vlmagent.envs import action_names, make_env
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import PPOConfig, preset
from vlmagent.ppo.rollout import EpisodeRunner, collect_episodes
from vlmagent.ppo.trainer import (
    TIMING_KEYS,
    ppo_update,
    resume,
    rollout_advantages,
    train,
)
from vlmagent.seeding import seed_everything

SMALL = {"image_size": 40}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test and module fixture of this file runs on one torch thread."""


def group_config(**kw) -> PPOConfig:
    base = replace(preset("default", "cnn"), advantage="grpo", num_envs=4, group_size=2,
                   total_steps=120, num_minibatches=2, update_epochs=2, seed=3,
                   final_eval_episodes=0)
    return replace(base, **kw)


def cnn_agent(env="frozenlake", seed=3):
    seed_everything(seed)
    return CNNAgent(action_names(env), image_size=40, hidden_size=32)


def metric_lines(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING_KEYS} for x in lines]


def params_of(agent):
    return torch.cat([p.detach().flatten() for p in agent.parameters()])


def test_an_episode_batch_is_one_complete_episode_per_env_in_same_seed_groups():
    agent = cnn_agent()
    runner = EpisodeRunner([make_env("frozenlake", **SMALL) for _ in range(4)], 2, seed=3)
    batch = collect_episodes(agent, runner, state_keys=True)
    lengths = batch.valid.sum(0)
    assert [e.length for e in batch.episodes] == lengths.tolist()
    assert batch.steps_taken == int(lengths.sum())
    # Each episode ends exactly at its last valid step, and only there.
    for n, length in enumerate(lengths.tolist()):
        done = batch.terminated[:, n] | batch.truncated[:, n]
        assert done[length - 1] and not done[:length - 1].any()
        assert not batch.valid[length:, n].any()
    assert batch.groups.tolist() == [0, 0, 1, 1]
    # The envs of a group start in the same state, the groups in different ones.
    first = [batch.obs["text"][0][n] + str(batch.obs["image"][0, n].sum()) for n in range(4)]
    assert first[0] == first[1] and first[2] == first[3] and first[0] != first[2]
    assert batch.step_keys[0, 0] == batch.step_keys[0, 1] != batch.step_keys[0, 2]
    assert runner.batches == 1 and runner.next_seeds() != runner.next_seeds()


def test_the_seeds_are_never_evaluation_seeds():
    from vlmagent.evaluate import EVAL_SEED_BASE

    runner = EpisodeRunner([None] * 8, 4, seed=123456789)
    seeds = [s for _ in range(200) for s in runner.next_seeds()]
    assert max(seeds) < EVAL_SEED_BASE


@pytest.mark.parametrize("estimator", ["grpo", "rloo", "gigpo"])
def test_training_runs_by_steps_and_leaves_the_critic_alone(estimator, tmp_path):
    agent = cnn_agent()
    critic = torch.cat([p.detach().flatten() for p in agent.trainable_groups()["value"]])
    policy = torch.cat([p.detach().flatten() for p in agent.trainable_groups()["policy"]])
    result = train(agent, "frozenlake", group_config(advantage=estimator, lr=1e-2),
                   tmp_path / "run", env_options=SMALL)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [m["global_step"] for m in lines]
    assert result.status == "completed" and steps[-1] >= 120 > steps[-2]
    assert all(b > a for a, b in zip(steps, steps[1:], strict=False))
    assert all(m["value_loss"] is None and m["explained_variance"] is None for m in lines)
    assert all(m["value_lr"] is None for m in lines)
    assert all(m["episodes"] == 4 * (i + 1) for i, m in enumerate(lines))
    assert all(0 <= m["groups_zero"] <= 1 for m in lines)
    if estimator == "gigpo":
        assert all(0 <= m["step_grouped"] <= 1 and m["step_group_size"] >= 1 for m in lines)
    after = torch.cat([p.detach().flatten() for p in agent.trainable_groups()["value"]])
    assert torch.equal(after, critic)  # not trained, not stepped
    moved = torch.cat([p.detach().flatten() for p in agent.trainable_groups()["policy"]])
    if not all(m["skipped"] for m in lines):
        assert not torch.equal(moved, policy)


def test_the_learning_rate_anneals_by_the_steps_taken(tmp_path):
    train(cnn_agent(), "frozenlake", group_config(total_steps=300), tmp_path / "run",
          env_options=SMALL)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    for before, line in zip(lines, lines[1:], strict=False):
        assert line["lr"] == pytest.approx(1e-4 * max(0.0, 1 - before["global_step"] / 300))


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("ref")
    agent = cnn_agent()
    train(agent, "frozenlake", group_config(advantage="gigpo", total_steps=240,
                                            checkpoint_every=60), root / "run",
          env_options=SMALL)
    return root / "run", params_of(agent)


def test_resume_of_an_episode_run_is_exact(reference_run, tmp_path):
    ref_dir, ref_params = reference_run
    assert len(metric_lines(ref_dir)) >= 3
    step_dirs = sorted((ref_dir / "checkpoints").iterdir(),
                       key=lambda p: int(p.name.split("-")[1]))
    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    shutil.rmtree(run / "final")
    for later in step_dirs[1:]:  # as if killed after the first checkpoint
        shutil.rmtree(run / "checkpoints" / later.name)
    first = int(step_dirs[0].name.split("-")[1])
    lines = (run / "metrics.jsonl").read_text().splitlines()
    kept = [x for x in lines if json.loads(x)["global_step"] <= first]
    (run / "metrics.jsonl").write_text("\n".join(kept) + "\n")
    done = resume(run)
    assert done.status == "completed"
    assert metric_lines(run) == metric_lines(ref_dir)
    assert torch.equal(params_of(rebuild_agent(run / "final")), ref_params)
    state = load_checkpoint(run / "final").trainer_state()
    assert state["ranks"][0]["envs"]["episode_batches"] == len(metric_lines(ref_dir))


def test_an_update_without_signal_takes_no_step():
    """Every episode of every group ends the same way: all advantages are 0, the groups
    are dropped, and no optimizer step is taken (no entropy-only Adam step)."""
    agent = cnn_agent()
    runner = EpisodeRunner([make_env("frozenlake", **SMALL) for _ in range(4)], 2, seed=3)
    batch = collect_episodes(agent, runner)
    batch.rewards.zero_()  # as if every episode failed
    config = group_config(ent_coef=0.01)
    adv = rollout_advantages(batch, config)
    assert adv.metrics["groups_zero"] == 1.0 and float(adv.weights.sum()) == 0.0
    params = [p for ps in agent.trainable_groups().values() for p in ps]
    steps = []

    class Counting(torch.optim.Adam):
        def step(self, closure=None):
            steps.append(1)
            return super().step(closure)

    before = params_of(agent)
    stats = ppo_update(agent, Counting(params, lr=1e-2), params, batch, adv, config,
                       np.random.default_rng(0))
    assert stats["skipped"] == 1 and steps == []
    assert torch.equal(params_of(agent), before)


def test_a_group_without_signal_leaves_the_update_and_each_episode_weighs_once():
    agent = cnn_agent()
    runner = EpisodeRunner([make_env("frozenlake", **SMALL) for _ in range(4)], 2, seed=3)
    batch = collect_episodes(agent, runner)
    batch.rewards.zero_()
    last = batch.valid.sum(0) - 1
    batch.rewards[last[2], 2] = 1.0  # only group 1 (envs 2, 3) has a difference
    adv = rollout_advantages(batch, group_config())
    lengths = batch.valid.sum(0).double()
    assert adv.metrics["groups_zero"] == 0.5
    assert float(adv.weights[:, :2].sum()) == 0.0
    for n in (2, 3):
        assert float(adv.weights[:, n].sum()) == pytest.approx(1.0)  # 1/L per step
        assert float(adv.weights[0, n]) == pytest.approx(1 / float(lengths[n]))
    kept = group_config(drop_zero_groups=False, episode_mean=False)
    assert float(rollout_advantages(batch, kept).weights.sum()) == float(lengths.sum())


@pytest.mark.parametrize(("kw", "message"), [
    ({"advantage": "grpo", "group_size": 1}, "at least 2"),
    ({"advantage": "gigpo", "num_envs": 6, "group_size": 4}, "must divide"),
    ({"advantage": "ppo"}, "unknown advantage estimator"),
])
def test_impossible_combinations_are_user_errors(kw, message):
    with pytest.raises(VlmAgentError, match=message):
        group_config(**kw)


def test_the_cli_says_it_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from vlmagent.cli import app

    res = CliRunner().invoke(app, ["train", "--env", "frozenlake", "--agent", "cnn",
                                   "--advantage", "grpo", "--num-envs", "6", "--group-size",
                                   "4", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1] == "error: --group-size 4 must divide --num-envs 6"


DDP_SCRIPT = textwrap.dedent(
    """
    import hashlib, json, sys
    from dataclasses import replace
    from pathlib import Path
    import torch
    from vlmagent.agents.cnn import CNNAgent
    from vlmagent.envs import action_names
    from vlmagent.ppo.config import preset
    from vlmagent.ppo.trainer import train
    from vlmagent.ppo.distributed import make_accelerator
    from vlmagent.seeding import seed_everything

    out = Path(sys.argv[1])
    acc = make_accelerator()
    seed_everything(100 + acc.process_index)  # different inits: rank 0's must win
    agent = CNNAgent(action_names("frozenlake"), image_size=40, hidden_size=16)
    cfg = replace(preset("default", "cnn"), advantage="grpo", num_envs=4, group_size=2,
                  total_steps=150, num_minibatches=2, final_eval_episodes=0)
    res = train(agent, "frozenlake", cfg, out, env_options={"image_size": 40},
                accelerator=acc)
    flat = torch.cat([p.detach().flatten() for p in agent.parameters()])
    digest = lambda t: hashlib.sha1(t.numpy().tobytes()).hexdigest()
    (out / f"rank{acc.process_index}.json").write_text(json.dumps({
        "final": digest(flat), "status": res.status, "step": res.global_step}))
    """
)


@pytest.mark.slow
def test_two_processes_play_their_own_groups_and_stay_identical(tmp_path, two_processes):
    out = tmp_path / "run"
    two_processes(DDP_SCRIPT, out)
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert ranks[0]["final"] == ranks[1]["final"]
    assert ranks[0]["step"] == ranks[1]["step"] >= 150
    lines = metric_lines(out)
    assert all(m["episodes"] == 8 * (i + 1) for i, m in enumerate(lines))  # both ranks' groups
    state = load_checkpoint(out / "final").trainer_state()
    assert [r["envs"]["episode_batches"] for r in state["ranks"]] == [len(lines)] * 2
