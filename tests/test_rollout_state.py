"""EnvRunner's replay-based state: a resume continues the envs bit for bit, through the
SyncVectorEnv's public API only, and fails loudly when gymnasium stops behaving as relied on.

The gymnasium behaviours the restore relies on (pinned gymnasium 1.4): a masked reset
(``options={"reset_mask": m}``) restarts only the masked envs and clears their pending
autoreset; with next-step autoreset, the step after an episode's end resets the env
(action ignored, reward 0). ``test_gymnasium_masked_reset_and_next_step_autoreset`` checks
them directly; the resume tests check their sum.
"""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest

from vlmagent.envs import make_env, make_vec_env
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.rollout import EnvRunner

# 4x4 maps and 6-step episodes: holes, goals and time limits all come up within a few steps.
OPTIONS = {"image_size": 16, "size": 4, "max_steps": 6}
SEEDS = [5, 6, 7]
N = len(SEEDS)


def new_runner(seeds=SEEDS) -> EnvRunner:
    return EnvRunner(make_vec_env("frozenlake", N, **OPTIONS), seeds)


def snapshot(runner: EnvRunner, out=None) -> dict:
    """Everything observable after a step, copied."""
    rewards, terminated, truncated, episodes = out if out is not None else (None,) * 4
    return copy.deepcopy({
        "rewards": rewards, "terminated": terminated, "truncated": truncated,
        "episodes": episodes, "image": runner.next_obs["image"],
        "text": list(runner.next_obs["text"]), "next_done": runner.next_done,
    })


def assert_same(a: dict, b: dict, where: str) -> None:
    for key in ("rewards", "terminated", "truncated", "image", "next_done"):
        x, y = a[key], b[key]
        if x is None:
            assert y is None
            continue
        assert x.dtype == y.dtype and np.array_equal(x, y), f"{key} differs {where}"
    assert a["text"] == b["text"], f"text differs {where}"
    assert a["episodes"] == b["episodes"], f"finished episodes differ {where}"


def reference_run(steps: int):
    """One uninterrupted run: its actions, the state_dict and snapshot after each step."""
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 4, (steps, N))
    live = new_runner()
    states, snaps = [live.state_dict()], [snapshot(live)]
    for t in range(steps):
        snaps.append(snapshot(live, live.step(actions[t])))
        states.append(copy.deepcopy(live.state_dict()))
    return actions, states, snaps


def test_a_resume_at_any_step_continues_bit_for_bit():
    """Save after every step of a run, load into a fresh runner (other seeds, or one that
    has been stepped into pending autoresets of its own), continue with the same actions:
    the observations, rewards, done flags and episodes are those of the unstopped run,
    including the autoreset step right after a save at an episode's end."""
    steps, horizon = 36, 7
    actions, states, snaps = reference_run(steps + horizon)
    seen = {"pending autoreset": 0, "fresh after autoreset": 0, "mid-episode": 0,
            "truncated": 0}
    dirty_rng = np.random.default_rng(1)
    for t in range(steps + 1):
        state = states[t]
        for i in range(N):
            seen["pending autoreset"] += state["next_done"][i]
            seen["fresh after autoreset"] += "rng" in state["start"][i] and not state["actions"][i]
            seen["mid-episode"] += bool(state["actions"][i]) and not state["next_done"][i]
        seen["truncated"] += bool(snaps[t]["truncated"] is not None and snaps[t]["truncated"].any())
        restored = new_runner([0, 1, 2])
        if t % 2:  # a runner that was used before loading: its venv has its own state
            while not restored.next_done.any():
                restored.step(dirty_rng.integers(0, 4, N))
        restored.load_state_dict(copy.deepcopy(state))
        got = snapshot(restored)
        for key in ("image", "text", "next_done"):
            assert np.array_equal(got[key], snaps[t][key]), f"{key} differs right after load at {t}"
        assert restored.state_dict() == state
        for k in range(t, t + horizon):
            assert_same(snapshot(restored, restored.step(actions[k])), snaps[k + 1],
                        f"at step {k + 1} after a resume at step {t}")
    assert all(seen.values()), seen  # every kind of env state was saved and resumed


class Twins:
    """Single envs driven by the gymnasium semantics the restore relies on."""

    def __init__(self, n: int) -> None:
        self.envs = [make_env("frozenlake", **OPTIONS) for _ in range(n)]
        self.pending = [False] * n
        self.obs: list = [None] * n

    def reset(self, seeds, mask) -> None:
        for i, env in enumerate(self.envs):
            if mask[i]:  # a masked reset: only these, and no autoreset pending after it
                self.obs[i], _ = env.reset(seed=seeds[i])
                self.pending[i] = False

    def step(self, actions):
        rewards, ends = [], []
        for i, env in enumerate(self.envs):
            if self.pending[i]:  # next-step autoreset: reset, action ignored, reward 0
                self.obs[i], _ = env.reset()
                reward, term, trunc = 0.0, False, False
            else:
                self.obs[i], reward, term, trunc, _ = env.step(int(actions[i]))
            self.pending[i] = bool(term or trunc)
            rewards.append(reward)
            ends.append((term, trunc))
        return rewards, ends


def test_gymnasium_masked_reset_and_next_step_autoreset():
    """The SyncVectorEnv behaviours the restore relies on, step by step against single
    envs: masked resets (of an env with a pending autoreset, and next to one) and
    next-step autoresets."""
    venv = make_vec_env("frozenlake", 2, **OPTIONS)
    assert venv.autoreset_mode == gym.vector.AutoresetMode.NEXT_STEP
    twins = Twins(2)

    def check(obs, where):
        for i in range(2):
            assert np.array_equal(obs["image"][i], twins.obs[i]["image"]), f"env {i} {where}"
            assert obs["text"][i] == twins.obs[i]["text"], f"env {i} {where}"

    obs, _ = venv.reset(seed=[3, 4])
    twins.reset([3, 4], [True, True])
    check(obs, "after reset")
    rng = np.random.default_rng(2)
    covered = {"masked pending": 0, "unmasked pending": 0, "autoreset": 0}
    for t in range(40):
        actions = rng.integers(0, 4, 2)
        covered["autoreset"] += sum(twins.pending)
        obs, reward, term, trunc, _ = venv.step(actions)
        rewards, ends = twins.step(actions)
        check(obs, f"after step {t}")
        assert list(reward) == rewards and list(zip(term, trunc, strict=True)) == ends
        if any(twins.pending) and t % 3:
            mask = np.array([t % 2 == 0, t % 2 == 1])
            covered["masked pending"] += twins.pending[t % 2]
            covered["unmasked pending"] += twins.pending[1 - t % 2]
            seeds = [100 + t if m else None for m in mask]
            obs, _ = venv.reset(seed=seeds, options={"reset_mask": mask})
            twins.reset(seeds, mask)
            check(obs, f"after the masked reset at {t}")
    assert all(covered.values()), covered
    venv.close()


def saved_state(predicate) -> dict:
    """The state_dict of the first step of the reference run that satisfies ``predicate``."""
    _, states, _ = reference_run(40)
    for state in states:
        if predicate(state):
            return state
    raise AssertionError("no such state in the reference run")


def one_line_error(runner: EnvRunner, state: dict, match: str) -> None:
    with pytest.raises(VlmAgentError, match=match) as err:
        runner.load_state_dict(state)
    assert "\n" not in str(err.value)


def test_a_gymnasium_without_masked_reset_fails_loudly(monkeypatch):
    """Before gymnasium 1.1, ``reset_mask`` was passed on to every env and ALL envs reset:
    the restore must refuse, not resume a different run."""
    state = saved_state(lambda s: any(s["actions"]) and not all(s["actions"]))
    runner = new_runner()
    real_reset = gym.vector.SyncVectorEnv.reset

    def reset_all(seed=None, options=None):
        options = dict(options or {})
        options.pop("reset_mask", None)
        return real_reset(runner.envs, seed=seed, options=options)

    monkeypatch.setattr(runner.envs, "reset", reset_all)
    one_line_error(runner, state, "did not reproduce its observation")


def test_a_replay_that_disagrees_with_the_checkpoint_fails_loudly(monkeypatch):
    pending = saved_state(lambda s: any(s["next_done"]))
    # The vector env does not report the episode end the checkpoint says happened.
    runner = new_runner()
    real_step = runner.envs.step

    def step_without_ends(actions):
        obs, reward, term, trunc, info = real_step(actions)
        return obs, reward, np.zeros_like(term), np.zeros_like(trunc), info

    monkeypatch.setattr(runner.envs, "step", step_without_ends)
    one_line_error(runner, pending, "did not reproduce its done flag")
    # A tampered observation fingerprint.
    bad = copy.deepcopy(pending)
    bad["fingerprints"][2] = "0" * 40
    one_line_error(new_runner(), bad, "env 2 .* did not reproduce its observation")
    # A done flag on an env with no actions in its episode.
    fresh = copy.deepcopy(saved_state(lambda s: not all(s["actions"])))
    fresh["next_done"][[bool(a) for a in fresh["actions"]].index(False)] = True
    one_line_error(new_runner(), fresh, "inconsistent")
