"""The PPO loop: it learns, writes its outputs, is deterministic, resumes exactly (also
after Ctrl-C), handles autoreset steps, and averages gradients over 2 processes."""

import copy
import json
import shutil
import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from vlmagent.agents.cnn import CNNAgent
from vlmagent.agents.random import RandomAgent
from vlmagent.checkpoint import load_checkpoint, rebuild_agent
from vlmagent.envs import action_names, make_vec_env
from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import evaluate
from vlmagent.ppo.advantages import Advantages
from vlmagent.ppo.config import PPOConfig, preset
from vlmagent.ppo.gae import compute_gae
from vlmagent.ppo.rollout import EnvRunner, collect_rollout
from vlmagent.ppo.trainer import TIMING_KEYS, ppo_update, resume, train
from vlmagent.seeding import seed_everything

EMPTY = "MiniGrid-Empty-5x5-v0"
SMALL = {"image_size": 40}
METRIC_KEYS = {
    "global_step", "episodes", "mean_return", "std_return", "success_rate", "mean_length",
    "policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac", "explained_variance",
    "sps", "lr",
}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test and module fixture of this file runs on one torch thread."""


def tiny_config(**kw) -> PPOConfig:
    base = replace(preset("default", "cnn"), num_envs=2, num_steps=32, total_steps=4 * 64,
                   num_minibatches=2, update_epochs=2, seed=3)
    return replace(base, **kw)


def cnn_agent(env=EMPTY, seed=3, hidden=32):
    seed_everything(seed)
    return CNNAgent(action_names(env), image_size=40, hidden_size=hidden)


def metric_lines(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING_KEYS} for x in lines]


def params_of(agent):
    return torch.cat([p.detach().flatten() for p in agent.parameters()])


@pytest.mark.slow
def test_cnn_learns_empty_5x5(tmp_path):
    config = replace(preset("default", "cnn"), num_envs=4, num_steps=64, total_steps=8192,
                     lr=1e-3, value_lr=1e-3, seed=1, eval_every=4096, eval_episodes=10)
    agent = cnn_agent(seed=1, hidden=64)
    untrained = evaluate(copy.deepcopy(agent), EMPTY, episodes=10, seed=0, env_options=SMALL)
    result = train(agent, EMPTY, config, tmp_path / "run", env_options=SMALL)
    assert result.status == "completed" and result.global_step == 8192
    trained = evaluate(agent, EMPTY, episodes=10, seed=0, env_options=SMALL)
    assert trained.mean_return >= 0.9, trained.to_dict()
    # Random macros already reach the goal (return ~0.78); learning means short episodes.
    assert trained.mean_length < untrained.mean_length / 2
    assert metric_lines(tmp_path / "run")[-1]["mean_return"] >= 0.8
    evals = [json.loads(x) for x in (tmp_path / "run" / "eval.jsonl").read_text().splitlines()]
    assert [e["global_step"] for e in evals] == [4096, 8192]
    assert evals[-1]["episodes"] == 10 and evals[-1]["mean_return"] >= 0.8


def test_outputs_of_a_run(tmp_path):
    config = tiny_config(checkpoint_every=128)
    agent = cnn_agent()
    seen = []
    result = train(agent, EMPTY, config, tmp_path / "run", env_options=SMALL, tensorboard=True,
                   on_update=seen.append)
    run = tmp_path / "run"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"] == EMPTY and cfg["env_options"] == SMALL
    assert cfg["agent"] == agent.describe() and cfg["ppo"] == config.to_dict()
    assert cfg["seed"] == 3 and "package_version" in cfg
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [m["global_step"] for m in lines] == [64, 128, 192, 256]
    assert all(METRIC_KEYS <= set(m) for m in lines)
    assert lines[0]["lr"] == pytest.approx(1e-4) and lines[-1]["lr"] == pytest.approx(2.5e-5)
    assert [m["global_step"] for m in seen] == [64, 128, 192, 256]
    assert seen[0]["total_steps"] == 256
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step-128"]
    assert load_checkpoint(run / "checkpoints" / "step-128").global_step == 128
    assert result.checkpoint == run / "final" and load_checkpoint(run / "final").resumable
    assert list((run / "tensorboard").glob("events.out.tfevents.*"))
    obs = {"image": np.zeros((2, 40, 40, 3), np.uint8), "text": ["", ""]}
    assert torch.equal(rebuild_agent(run / "final").action_probs(obs), agent.action_probs(obs))


@pytest.mark.slow
def test_same_seed_same_run_other_seed_other_run(tmp_path):
    runs = []
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        train(cnn_agent(seed=seed), EMPTY, tiny_config(seed=seed, total_steps=128),
              tmp_path / name, env_options=SMALL)
        runs.append(metric_lines(tmp_path / name))
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """An uninterrupted FrozenLake run (random maps: the env RNG matters) of 4 updates."""
    root = tmp_path_factory.mktemp("ref")
    agent = cnn_agent("frozenlake")
    train(agent, "frozenlake", tiny_config(checkpoint_every=128), root / "run", env_options=SMALL)
    return root / "run", params_of(agent)


def test_resume_from_a_periodic_checkpoint_is_exact(reference_run, tmp_path):
    ref_dir, ref_params = reference_run
    run = tmp_path / "run"
    shutil.copytree(ref_dir, run)
    shutil.rmtree(run / "final")  # as if killed after step 192
    result = resume(run)
    assert result.status == "completed"
    assert metric_lines(run) == metric_lines(ref_dir)
    assert torch.equal(params_of(rebuild_agent(run / "final")), ref_params)


def test_ctrl_c_saves_and_resume_is_exact(reference_run, tmp_path):
    ref_dir, ref_params = reference_run

    def stop_after_first(metrics):
        if metrics["update"] == 1:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    stopped = train(cnn_agent("frozenlake"), "frozenlake", tiny_config(checkpoint_every=128),
                    run, env_options=SMALL, on_update=stop_after_first)
    assert stopped.interrupted and stopped.global_step == 64
    assert stopped.checkpoint == run / "checkpoints" / "step-64"
    assert "resume with vlmagent train --resume" in stopped.message
    assert len(metric_lines(run)) == 1
    done = resume(run)
    assert done.status == "completed" and done.global_step == 256
    assert metric_lines(run) == metric_lines(ref_dir)
    assert torch.equal(params_of(rebuild_agent(run / "final")), ref_params)


def test_env_runner_state_restores_envs_exactly():
    rng = np.random.default_rng(0)
    live = EnvRunner(make_vec_env("frozenlake", 3, **SMALL), [5, 6, 7])
    # Run until one env has just finished (its next step is the autoreset step) while
    # another is in the middle of an episode.
    for _ in range(500):
        live.step(rng.integers(0, 4, 3))
        if live.next_done.any() and (live.ep_length > 0).any():
            break
    assert live.next_done.any() and (live.ep_length > 0).any()
    restored = EnvRunner(make_vec_env("frozenlake", 3, **SMALL), [0, 1, 2])
    restored.load_state_dict(live.state_dict())
    assert np.array_equal(restored.next_obs["image"], live.next_obs["image"])
    for _ in range(60):
        actions = rng.integers(0, 4, 3)
        a, b = live.step(actions), restored.step(actions)
        assert all(np.array_equal(x, y) for x, y in zip(a[:3], b[:3], strict=True))
        assert a[3] == b[3]
        assert live.next_obs["text"] == restored.next_obs["text"]
        assert np.array_equal(live.next_obs["image"], restored.next_obs["image"])


def frozenlake_rollout(agent, steps=32):
    runner = EnvRunner(make_vec_env("frozenlake", 2, **SMALL), [11, 12])
    rollout = collect_rollout(agent, runner, steps)
    adv, ret = compute_gae(rollout.rewards, rollout.values, rollout.terminated,
                           rollout.truncated, rollout.next_value, valid=rollout.valid,
                           gamma=0.99, lam=0.95)
    return rollout, adv, ret


def run_update(agent, rollout, adv, ret, config):
    params = [p for ps in agent.trainable_groups().values() for p in ps]
    opt = torch.optim.Adam(params, lr=1e-3, eps=1e-5)
    ppo_update(agent, opt, params, rollout, Advantages(adv, ret), config, np.random.default_rng(0))
    return params_of(agent)


@pytest.mark.parametrize("scope", ["minibatch", "batch"])
def test_grad_accum_averages_minibatch_gradients_into_one_step(scope):
    """grad_accum=2 over 2 minibatches: ONE optimizer step with the mean of the two
    minibatch gradients, checked against the loss pieces computed by hand. Advantages are
    normalized per minibatch (CleanRL) or, with norm_adv_scope="batch", once over the
    rollout's real transitions."""
    from vlmagent.ppo.loss import entropy_loss, normalize_advantages, policy_loss, value_loss

    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    config = tiny_config(num_minibatches=2, update_epochs=1, grad_accum=2, max_grad_norm=1e9,
                         norm_adv_scope=scope)
    params = [p for ps in agent.trainable_groups().values() for p in ps]
    steps, seen = [], []

    class Spy(torch.optim.SGD):
        def step(self, closure=None):
            steps.append(1)
            seen.append(torch.cat([p.grad.reshape(-1) for p in params]).clone())
            return super().step(closure)

    ref_agent = copy.deepcopy(agent)
    ppo_update(agent, Spy(params, lr=0.0), params, rollout, Advantages(adv, ret), config,
               np.random.default_rng(0))
    assert len(steps) == 1

    # The reference: the same permutation, each minibatch's loss, gradients averaged.
    valid = np.flatnonzero(rollout.valid.reshape(-1).numpy())
    flat_adv = adv.reshape(-1).clone()
    if scope == "batch":
        flat_adv[valid] = normalize_advantages(flat_adv[valid])
    perm = np.random.default_rng(0).permutation(valid)
    ref_params = [p for ps in ref_agent.trainable_groups().values() for p in ps]
    grads = []
    for mb in np.array_split(perm, 2):
        ref_agent.zero_grad()
        lp, en, v = ref_agent.evaluate_actions(rollout.flat_obs(mb), rollout.actions.reshape(-1)[mb])
        mb_adv = flat_adv[mb] if scope == "batch" else normalize_advantages(flat_adv[mb])
        pg = policy_loss(lp, rollout.logprobs.reshape(-1)[mb], mb_adv, config.clip_coef)
        vl = value_loss(v, rollout.values.reshape(-1)[mb], ret.reshape(-1)[mb], config.clip_coef,
                        config.clip_vloss)
        (pg.pg_loss - config.ent_coef * entropy_loss(en) + config.vf_coef * vl).backward()
        grads.append(torch.cat([p.grad.reshape(-1) for p in ref_params]))
    assert torch.allclose(seen[0], (grads[0] + grads[1]) / 2, atol=1e-6)


def optimizer_steps(agent, rollout, adv, ret, config, lr=0.0) -> tuple[int, dict]:
    """(optimizer steps taken, stats) of one update of a copy of ``agent`` (Adam)."""
    agent = copy.deepcopy(agent)
    params = [p for ps in agent.trainable_groups().values() for p in ps]
    count: list[int] = []

    class Counting(torch.optim.Adam):
        def step(self, closure=None):
            count.append(1)
            return super().step(closure)

    stats = ppo_update(agent, Counting(params, lr=lr), params, rollout, Advantages(adv, ret), config,
                       np.random.default_rng(0))
    return len(count), stats


def test_grad_accum_sets_the_number_of_optimizer_steps():
    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    for accum, expected in ((1, 5), (2, 3), (5, 1)):
        config = tiny_config(num_minibatches=5, update_epochs=2, grad_accum=accum)
        assert optimizer_steps(agent, rollout, adv, ret, config)[0] == 2 * expected


def test_autoreset_steps_do_not_affect_the_update():
    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    invalid = ~rollout.valid
    assert invalid.any()  # FrozenLake episodes end often
    # Autoreset steps follow a done step and carry reward 0.
    done = rollout.terminated | rollout.truncated
    assert (rollout.rewards[invalid] == 0).all() and done[:-1][invalid[1:]].all()
    assert (adv[invalid] == 0).all()
    config = tiny_config(num_minibatches=2, update_epochs=1)
    clean = run_update(copy.deepcopy(agent), rollout, adv, ret, config)
    garbled = copy.copy(rollout)
    garbled.actions = torch.where(invalid, (rollout.actions + 1) % 4, rollout.actions)
    garbled.logprobs = torch.where(invalid, rollout.logprobs - 5.0, rollout.logprobs)
    garbled.values = torch.where(invalid, rollout.values + 100.0, rollout.values)
    ret2 = torch.where(invalid, ret - 100.0, ret)
    assert torch.equal(run_update(copy.deepcopy(agent), garbled, adv, ret2, config), clean)


def test_random_agent_runs_through_the_same_loop(tmp_path):
    agent = RandomAgent(action_names(EMPTY))
    result = train(agent, EMPTY, tiny_config(total_steps=128), tmp_path / "run", env_options=SMALL)
    lines = metric_lines(tmp_path / "run")
    assert result.status == "completed" and len(lines) == 2
    # Uniform policy over 5 actions, nothing trained.
    assert lines[0]["entropy"] == pytest.approx(np.log(5)) and lines[0]["approx_kl"] == 0
    assert isinstance(rebuild_agent(tmp_path / "run" / "final"), RandomAgent)


def test_user_errors(tmp_path):
    train(RandomAgent(action_names(EMPTY)), EMPTY, tiny_config(total_steps=64), tmp_path / "run",
          env_options=SMALL)
    with pytest.raises(VlmAgentError, match="already holds a training run"):
        train(RandomAgent(action_names(EMPTY)), EMPTY, tiny_config(), tmp_path / "run")
    with pytest.raises(VlmAgentError, match="less than one update"):
        train(RandomAgent(action_names(EMPTY)), EMPTY, tiny_config(total_steps=10), tmp_path / "x")
    with pytest.raises(VlmAgentError, match="does not exist"):
        resume(tmp_path / "nowhere")
    with pytest.raises(VlmAgentError, match="must be at least 1"):
        tiny_config(num_envs=0)
    with pytest.raises(VlmAgentError, match="unknown preset"):
        preset("huge", "cnn")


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
    env = "MiniGrid-Empty-5x5-v0"
    seed_everything(100 + acc.process_index)  # different inits: rank 0's must win
    agent = CNNAgent(action_names(env), image_size=40, hidden_size=16)
    init = torch.cat([p.detach().flatten() for p in agent.parameters()])
    cfg = replace(preset("default", "cnn"), total_steps=2 * 2 * 16 * 3, num_envs=2, num_steps=16)
    res = train(agent, env, cfg, out, env_options={"image_size": 40}, accelerator=acc)
    flat = torch.cat([p.detach().flatten() for p in agent.parameters()])
    digest = lambda t: hashlib.sha1(t.numpy().tobytes()).hexdigest()
    (out / f"rank{acc.process_index}.json").write_text(json.dumps({
        "final": digest(flat), "init": digest(init), "world": acc.num_processes,
        "status": res.status, "step": res.global_step}))
    """
)


@pytest.mark.slow
def test_two_processes_keep_identical_parameters(tmp_path, two_processes):
    out = tmp_path / "run"
    two_processes(DDP_SCRIPT, out)
    ranks = [json.loads((out / f"rank{r}.json").read_text()) for r in (0, 1)]
    assert all(r["world"] == 2 and r["status"] == "completed" and r["step"] == 192 for r in ranks)
    assert ranks[0]["init"] != ranks[1]["init"]
    assert ranks[0]["final"] == ranks[1]["final"]
    assert ranks[0]["final"] != ranks[0]["init"]
    # Rank 0 alone writes; the global step counts both processes' envs.
    assert [m["global_step"] for m in metric_lines(out)] == [64, 128, 192]
    state = load_checkpoint(out / "final").trainer_state()
    seeds = [r["envs"]["seeds"] for r in state["ranks"]]
    assert seeds == [[1, 2], [3, 4]]  # seed + rank * num_envs + i


def test_max_kl_stops_the_update_once_the_policy_moved_that_far():
    """The first minibatch sees the rollout's own policy (exact KL 0) and steps; with a
    tiny max_kl the next minibatch has moved past it, so the update stops there."""
    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    assert rollout.action_log_probs.shape == (*rollout.actions.shape, 4)
    for max_kl, expected_steps in ((None, 2 * 4), (1e-12, 1)):
        config = tiny_config(num_minibatches=4, update_epochs=2, max_kl=max_kl)
        steps, stats = optimizer_steps(agent, rollout, adv, ret, config, lr=1e-2)
        assert steps == expected_steps
        assert stats["kl"] >= 0


def test_exact_kl_against_a_hand_computed_value():
    from vlmagent.ppo.trainer import exact_kl

    old = torch.log(torch.tensor([[0.5, 0.25, 0.25], [1 / 3, 1 / 3, 1 / 3]]))
    new = torch.log(torch.tensor([[0.25, 0.5, 0.25], [1 / 3, 1 / 3, 1 / 3]]))
    # First state: 0.5 ln 2 + 0.25 ln 0.5 = 0.25 ln 2; second: 0.
    assert float(exact_kl(old, new)) == pytest.approx(0.25 * np.log(2) / 2)


def test_target_kl_ends_the_epochs_once_the_mean_approx_kl_passes_it():
    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    for target_kl, expected_steps in ((None, 3 * 4), (1e-12, 4), (1e9, 3 * 4)):
        config = tiny_config(num_minibatches=4, update_epochs=3, target_kl=target_kl)
        assert optimizer_steps(agent, rollout, adv, ret, config, lr=1e-2)[0] == expected_steps


def policy_gradient(agent, rollout, adv, ret, config):
    """The policy group's gradient of the first (only) optimizer step of one update."""
    agent = copy.deepcopy(agent)
    params = [p for ps in agent.trainable_groups().values() for p in ps]
    policy = agent.trainable_groups()["policy"]
    seen = []

    class Spy(torch.optim.SGD):
        def step(self, closure=None):
            seen.append(torch.cat([p.grad.reshape(-1) for p in policy]).clone())
            return super().step(closure)

    ppo_update(agent, Spy(params, lr=0.0), params, rollout, Advantages(adv, ret), config,
               np.random.default_rng(0))
    return seen[0]


@pytest.mark.parametrize("norm_adv", [True, False])
def test_norm_adv_decides_whether_the_advantage_scale_reaches_the_gradient(norm_adv):
    """Without normalization, advantages x10 give a policy gradient x10 (in the linear,
    unclipped regime of the first step); with it, the same gradient."""
    agent = cnn_agent("frozenlake")
    rollout, adv, ret = frozenlake_rollout(agent)
    config = tiny_config(num_minibatches=1, update_epochs=1, norm_adv=norm_adv, ent_coef=0.0,
                         vf_coef=0.0, max_grad_norm=1e9)
    g1 = policy_gradient(agent, rollout, adv, ret, config)
    g10 = policy_gradient(agent, rollout, adv * 10, ret, config)
    assert g1.abs().max() > 0
    expected = g1 if norm_adv else 10 * g1
    assert torch.allclose(g10, expected, rtol=1e-4, atol=1e-7)


def test_each_learning_rate_reaches_its_own_parameter_group(tmp_path):
    """lr moves the policy group and value_lr the value group, each alone."""
    for name, lrs in (("policy", {"lr": 1e-2, "value_lr": 1e-12}),
                      ("value", {"lr": 1e-12, "value_lr": 1e-2})):
        agent = cnn_agent()
        before = {g: torch.cat([p.detach().flatten() for p in ps]).clone()
                  for g, ps in agent.trainable_groups().items()}
        train(agent, EMPTY, tiny_config(total_steps=64, anneal_lr=False, **lrs),
              tmp_path / name, env_options=SMALL)
        moved = {g: float((torch.cat([p.detach().flatten() for p in ps]) - before[g]).abs().max())
                 for g, ps in agent.trainable_groups().items()}
        other = "value" if name == "policy" else "policy"
        assert moved[name] > 1e-4 and moved[other] < 1e-8, moved
