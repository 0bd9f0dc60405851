"""The policy PPO trains is the policy that is evaluated, to 1e-6 in fp32.

A candidate cause of "training makes the policy worse" is a defect between the agent that
the trainer updates and the one that ``vlmagent eval`` rebuilds: a stale encoding, a kept
lower-layer state computed before an update, a difference between train and eval mode, or
a checkpoint that does not hold what was trained. After real PPO updates (so the adapters
and, with ``--policy-head``, the head are far from zero), these must all give the same
action probabilities on the same observations:

- the in-process agent in train mode, in eval mode, with its encoding cache (and the kept
  lower layers in it) and with the cache emptied;
- the scorer with the kept lower layers and one that recomputes every layer;
- the checkpoint rebuilt from disk, and the probabilities ``vlmagent eval``'s path
  (:func:`vlmagent.runs.load_for_eval` + :func:`vlmagent.evaluate.evaluate`) records for
  the states it plays.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from vlmagent import runs
from vlmagent.envs import make_vec_env
from vlmagent.evaluate import evaluate
from vlmagent.ppo.config import preset
from vlmagent.ppo.trainer import train
from vlmagent.scoring import ActionScorer

ENV = "MiniGrid-Empty-5x5-v0"
OPTIONS = {"image_size": 32}
TOL = {"atol": 1e-6, "rtol": 0.0}


@pytest.fixture(autouse=True, scope="module")
def _one_thread_here(one_torch_thread):
    """Every test of this file runs on one torch thread."""


def observations() -> dict:
    envs = make_vec_env(ENV, 3, **OPTIONS)
    obs, _ = envs.reset(seed=[70, 71, 72])
    return obs


def trained_run(model_dir, tmp_path, **agent_options):
    agent = runs.build_agent("vlm", ENV, OPTIONS, {"model": str(model_dir), "lora_r": 4,
                                                   **agent_options}, seed=3)
    cfg = replace(preset("default", "vlm"), num_envs=2, num_steps=4, total_steps=16,
                  num_minibatches=2, lr=5e-2, value_lr=1e-2, seed=3, final_eval_episodes=0)
    result = train(agent, ENV, cfg, tmp_path / "run", env_options=OPTIONS)
    assert result.status == "completed"
    return agent, tmp_path / "run"


@pytest.mark.slow
@pytest.mark.parametrize("options", [
    {"lora_layers": 0},
    {"lora_layers": 1},
    {"lora_layers": 1, "policy_head": True},
    {"lora_layers": 2, "policy_head": True, "prior_cutoff": 0.5},
], ids=["every-layer", "top-layer", "top-layer+head", "two-layers+head+cutoff"])
def test_the_trained_policy_is_the_evaluated_policy(tiny_idefics_dir, tmp_path, options):
    agent, run = trained_run(tiny_idefics_dir, tmp_path, **options)
    obs = observations()
    with torch.no_grad():
        agent.train()
        p_train = agent.action_probs(obs)
        p_train_again = agent.action_probs(obs)  # now from the encoding cache
        agent.eval()
        p_eval = agent.action_probs(obs)
        agent._encodings.clear()
        p_cold = agent.action_probs(obs)
    # The training moved the policy: otherwise this test compares zero-shot policies.
    with torch.no_grad(), agent.starting_policy():
        agent._encodings.clear()
        p_start = agent.action_probs(obs)
        agent._encodings.clear()
    assert (p_train - p_start).abs().max() > 1e-3
    for p in (p_train_again, p_eval, p_cold):
        torch.testing.assert_close(p, p_train, **TOL)

    # Every layer recomputed (no kept lower state) against the kept one.
    full = ActionScorer(agent.peft_model, agent.loaded.processor, agent.family, agent.prompts,
                        mode="prefix", action_norm=agent.cfg.action_norm,
                        value_input=agent.cfg.value_input, keep_lower=False)
    with torch.no_grad():
        out = full.score(obs["image"], list(obs["text"]), agent.action_names)
        kept = agent.scorer.score(obs["image"], list(obs["text"]), agent.action_names)
    torch.testing.assert_close(out.log_likelihoods, kept.log_likelihoods, **TOL)

    # The checkpoint, rebuilt the way `vlmagent eval --checkpoint RUN` does.
    rebuilt, info = runs.load_for_eval(run)
    assert info["global_step"] == 16
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.action_probs(obs), p_train, **TOL)

    # What `vlmagent eval` records for the states it plays equals the trained agent's policy.
    stats = evaluate(rebuilt, ENV, episodes=2, seed=0, env_options=OPTIONS, record=2)
    steps = [st for ep in stats.records for st in ep.steps]
    assert steps
    batch = {"image": np.stack([st.image for st in steps]), "text": [st.text for st in steps]}
    with torch.no_grad():
        trained = agent.action_probs(batch).double().numpy()
    recorded = np.stack([st.probs for st in steps])
    np.testing.assert_allclose(recorded, trained, atol=1e-6, rtol=0)
