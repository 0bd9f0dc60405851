"""Does the policy move? A fixed probe set of held-out states, measured after every update.

``probe_kl`` is the exact KL(starting policy || current policy) over every action, averaged
over the probe states; ``probe_entropy`` the current policy's mean entropy on them. Together
they tell "moves without improving" (KL grows, the return does not) from "does not move"
(KL stays near 0) without an evaluation, and show a policy collapsing (entropy falling to
0) as it happens.

The states are the starts of held-out episodes (env seeds of :func:`vlmagent.evaluate.
eval_seeds`, disjoint from training seeds) and the states a fixed random walk from them
reaches, so the set is the same for every agent and every run of an env. The starting
policy's probabilities on them are computed once, at the start of a fresh run (under
:meth:`Agent.starting_policy` where the agent has one: the zero-shot VLM), and kept in the
run folder (``RunDir.probe``), so a resumed run measures from the same start.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from vlmagent.agents.base import Agent
from vlmagent.fileio import write_json_atomic
from vlmagent.rundir import RunDir

#: Held-out evaluation seed of the probe's episodes (not the evaluations' default 0).
PROBE_EVAL_SEED = 7
#: States taken from each probe episode: its start, then every few random steps.
STATES_PER_EPISODE = 4
RANDOM_STEPS_BETWEEN = 3


def probe_states(env_name: str, env_options: dict[str, Any], count: int) -> dict[str, Any]:
    """``count`` states of env ``env_name``: ``{"image": (N, H, W, 3), "text": [N]}``."""
    from vlmagent.envs import make_env
    from vlmagent.episodes import quiet
    from vlmagent.evaluate import eval_seeds

    env = make_env(env_name, **env_options)
    rng = np.random.default_rng(PROBE_EVAL_SEED)
    images, texts = [], []
    try:
        episodes = -(-count // STATES_PER_EPISODE)
        for seed in eval_seeds(PROBE_EVAL_SEED, episodes):
            obs, _ = quiet(lambda s=seed: env.reset(seed=s))
            for k in range(STATES_PER_EPISODE):
                images.append(np.asarray(obs["image"]))
                texts.append(str(obs["text"]))
                if k == STATES_PER_EPISODE - 1:
                    break
                done = False
                for _ in range(RANDOM_STEPS_BETWEEN):
                    action = int(rng.integers(env.action_space.n))
                    obs, _, term, trunc, _ = quiet(lambda a=action: env.step(a))
                    if term or trunc:
                        done = True
                        break
                if done:
                    break
    finally:
        env.close()
    return {"image": np.stack(images[:count]), "text": texts[:count]}


def _probs(agent: Agent, states: dict[str, Any]) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([agent.action_probs({"image": states["image"][i:i + 64],
                                              "text": states["text"][i:i + 64]})
                          for i in range(0, len(states["text"]), 64)]).double().cpu()


@dataclass
class PolicyProbe:
    """The probe states and the starting policy's action probabilities on them (N, A)."""

    states: dict[str, Any]
    start: torch.Tensor

    @classmethod
    def open(cls, agent: Agent, env_name: str, env_options: dict[str, Any], count: int,
             run_dir: RunDir, fresh: bool) -> PolicyProbe | None:
        """The run's probe: measured now from the starting policy on a fresh run (and kept
        in the run folder), read back on a resume. None when ``count`` is 0 or the agent
        has no per-action distribution (a generating policy)."""
        if count <= 0 or getattr(agent, "generates", False):
            return None
        states = probe_states(env_name, env_options, count)
        path = run_dir.probe
        if not fresh and path.is_file():
            try:
                kept = json.loads(path.read_text())
                start = torch.tensor(kept["start_probs"], dtype=torch.float64)
                if start.shape == (len(states["text"]), agent.num_actions):
                    return cls(states, start)
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                pass  # measured again below, from the starting policy where there is one
            if agent.starting_policy() is None:
                return None  # a resumed CNN run without its probe: nothing to measure from
        ctx = agent.starting_policy()
        was_training = agent.training
        if ctx is None:
            start = _probs(agent, states)
        else:
            with ctx:
                start = _probs(agent, states)
        agent.train(was_training)
        write_json_atomic(path, {"env": env_name, "env_options": env_options,
                                 "states": len(states["text"]),
                                 "start_probs": start.tolist()})
        return cls(states, start)

    def measure(self, agent: Agent) -> dict[str, float]:
        """``probe_kl`` (exact KL(start || now), mean over states) and ``probe_entropy``."""
        was_training = agent.training
        now = _probs(agent, self.states)
        agent.train(was_training)
        tiny = torch.finfo(torch.float64).tiny
        kl = (self.start * (self.start.clamp_min(tiny).log() - now.clamp_min(tiny).log()))
        entropy = -(now * now.clamp_min(tiny).log()).sum(-1)
        return {"probe_kl": float(kl.sum(-1).mean()), "probe_entropy": float(entropy.mean())}
