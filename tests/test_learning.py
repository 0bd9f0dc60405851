"""Learning signals of the VLM agent, checked in isolation: the PPO update moves
probability toward the rewarded action of a one-state bandit; the log-probabilities the
update sees equal the rollout's (no stale or batch-dependent scores); the value head fits
a known return function."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from vlmagent.agents import make_agent
from vlmagent.envs import make_vec_env
from vlmagent.ppo.advantages import Advantages
from vlmagent.ppo.config import preset
from vlmagent.ppo.gae import compute_gae
from vlmagent.ppo.rollout import EnvRunner, Rollout, collect_rollout
from vlmagent.ppo.trainer import ppo_update
from vlmagent.seeding import seed_everything

ENV = "MiniGrid-Empty-5x5-v0"
OPTIONS = {"image_size": 32}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """One torch thread for this module."""


def vlm(model_dir, **kw):
    seed_everything(0)
    return make_agent("vlm", env=ENV, env_options=OPTIONS, model=str(model_dir), lora_r=4, **kw)


def bandit_rollout(agent, obs, target: int, steps: int) -> Rollout:
    """``steps`` one-step episodes from the same state per env: reward 1 for ``target``."""
    n = len(obs["text"])
    actions, logprobs, values = [], [], []
    for _ in range(steps):
        a, lp, v = agent.act(obs)
        actions.append(a)
        logprobs.append(lp)
        values.append(v)
    actions_t = torch.stack(actions)  # (T, N)
    done = torch.ones(steps, n, dtype=torch.bool)
    return Rollout(
        obs={"image": np.stack([obs["image"]] * steps), "text": [list(obs["text"])] * steps},
        actions=actions_t, logprobs=torch.stack(logprobs), values=torch.stack(values),
        rewards=(actions_t == target).float(), terminated=done,
        truncated=torch.zeros_like(done), valid=torch.ones_like(done),
        next_value=torch.zeros(n),
    )


def optimizer_for(agent, config):
    groups = agent.trainable_groups()
    param_groups = [{"params": groups["policy"], "lr": config.lr, "name": "policy"},
                    {"params": groups["value"], "lr": config.value_lr, "name": "value"}]
    params = groups["policy"] + groups["value"]
    return torch.optim.Adam(param_groups, eps=config.adam_eps), params


@pytest.mark.slow
def test_ppo_moves_probability_to_the_rewarded_action_of_a_bandit(tiny_idefics_dir):
    agent = vlm(tiny_idefics_dir)
    envs = make_vec_env(ENV, 2, **OPTIONS)
    obs, _ = envs.reset(seed=[0, 1])
    before = agent.action_probs(obs)
    target = int(before.mean(0).argmin())  # the least likely action at the start
    config = replace(preset("default", "vlm"), num_minibatches=2, update_epochs=2, lr=3e-3)
    optimizer, params = optimizer_for(agent, config)
    rng = np.random.default_rng(0)
    for _ in range(6):
        rollout = bandit_rollout(agent, obs, target, steps=16)
        adv, ret = compute_gae(rollout.rewards, rollout.values, rollout.terminated,
                               rollout.truncated, rollout.next_value, valid=rollout.valid,
                               gamma=config.gamma, lam=config.gae_lambda)
        ppo_update(agent, optimizer, params, rollout, Advantages(adv, ret), config, rng)
    after = agent.action_probs(obs)
    assert (after[:, target] > before[:, target] + 0.3).all(), (before, after)


def test_update_time_log_probs_equal_rollout_time_log_probs(tiny_idefics_dir):
    """The first minibatch of an update must see ratio 1: the same scores for the same
    (state, action), whatever the minibatch's composition and padding."""
    agent = vlm(tiny_idefics_dir)
    runner = EnvRunner(make_vec_env(ENV, 3, **OPTIONS), [5, 6, 7])
    rollout = collect_rollout(agent, runner, 6)
    flat_lp = rollout.logprobs.reshape(-1)
    flat_v = rollout.values.reshape(-1)
    for inds in (np.array([0, 17, 4, 9]), np.arange(18)[::-1].copy(), np.array([11])):
        with torch.no_grad():
            lp, _, v = agent.evaluate_actions(rollout.flat_obs(inds),
                                              rollout.actions.reshape(-1)[inds])
        assert torch.allclose(lp, flat_lp[inds], atol=1e-5)
        assert torch.allclose(v, flat_v[inds], atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("value_input", ["last", "mean", "last+mean"])
def test_value_head_fits_a_known_return_function(value_input):
    """The value head fits a return that is a function of the state, checked through the
    whole agent (scoring -> value features -> head). Two states can have almost the same features
    (0.09 apart where others are 3-7), so the return is made a function of the features:
    a squashed random projection, the kind of function the head must be able to learn."""
    seed_everything(0)
    agent = make_agent("vlm", env="frozenlake", lora_r=4, value_input=value_input)
    envs = make_vec_env("frozenlake", 1)
    seen: dict[str, np.ndarray] = {}
    obs1, _ = envs.reset(seed=100)
    rng = np.random.default_rng(0)
    while len(seen) < 12:  # twelve states with different descriptions
        seen.setdefault(obs1["text"][0], obs1["image"][0])
        obs1, *_ = envs.step(rng.integers(4, size=1))
    obs = {"image": np.stack(list(seen.values())), "text": list(seen)}
    with torch.no_grad():
        h = agent.scorer.score_encoded(agent._encode(obs["image"], obs["text"])).value_hidden
    z = (h - h.mean(0)) / (h.std(0) + 1e-6)
    target = torch.sigmoid(z @ torch.randn(h.shape[1], generator=torch.Generator().manual_seed(0))
                           / h.shape[1] ** 0.5)
    # The head trains on the features (fixed: only the head is in the optimizer); the
    # check at the end goes through the whole agent again.
    opt = torch.optim.Adam(agent.trainable_groups()["value"], lr=1e-3)
    for _ in range(300):
        opt.zero_grad()
        ((agent.value_head(h) - target) ** 2).mean().backward()
        opt.step()
    with torch.no_grad():
        _, value = agent.policy(obs)
    assert float(((value - target) ** 2).mean()) < 0.1 * float(target.var(unbiased=False))


@pytest.mark.parametrize("bootstrap", [False, True], ids=["timeout-ends", "bootstrap"])
def test_a_timeout_ends_the_return_unless_bootstrapping(bootstrap):
    """One env, three steps; the second is cut by the time limit. Values 0.5 everywhere,
    no reward. By default the timeout is worth 0 (the task failed); with
    bootstrap_truncation it is worth gamma * V(final observation)."""
    from vlmagent.ppo.trainer import rollout_advantages

    config = replace(preset("default", "vlm"), gamma=0.9, gae_lambda=1.0,
                     bootstrap_truncation=bootstrap)
    t, n = 3, 1
    rollout = Rollout(
        obs={}, actions=torch.zeros(t, n, dtype=torch.long), logprobs=torch.zeros(t, n),
        values=torch.full((t, n), 0.5), rewards=torch.zeros(t, n),
        terminated=torch.zeros(t, n, dtype=torch.bool),
        truncated=torch.tensor([[False], [True], [False]]),
        valid=torch.tensor([[True], [True], [False]]), next_value=torch.tensor([0.5]),
    )
    out = rollout_advantages(rollout, config)
    adv, ret = out.advantages, out.returns
    tail = 0.9 * 0.5 if bootstrap else 0.0  # return of step 1 (the timeout)
    assert ret[1, 0] == pytest.approx(tail)
    assert ret[0, 0] == pytest.approx(0.9 * tail)
    assert adv[2, 0] == 0  # the autoreset step
