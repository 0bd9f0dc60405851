"""Rollout collection: step the vector env with ``agent.act``, keep everything PPO needs.

Departures from CleanRL's inline rollout:

- The buffer keeps the observation dict as the env gives it, text included (VLM agents
  score prompts built from the text), not just an image tensor.
- Episode statistics are counted here, per env, from rewards and done flags, instead of
  read from a ``RecordEpisodeStatistics`` wrapper; the reward-0 autoreset step of
  gymnasium's next-step autoreset is not part of any episode.
- :class:`EnvRunner` records, per env, how its current episode started (the reset seed,
  or the env RNG's state just before the autoreset) and the actions taken since. That is
  the envs' whole state, so a checkpoint can rebuild them exactly by replaying at most
  one episode (no pickled env objects). It relies on the env's randomness coming from
  ``env.unwrapped.np_random`` alone, which holds for FrozenLake and MiniGrid/BabyAI;
  a fingerprint of the observation checks the replay. The replay goes through the
  vector env's public API (masked resets and one step, :func:`_replay_into`), so the
  SyncVectorEnv's own autoreset state comes out right without touching its internals.
"""

from __future__ import annotations

import copy
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
import torch

from vlmagent import threads
from vlmagent.agents.base import Agent, Obs
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.gae import valid_mask


@dataclass
class Episode:
    """One finished episode."""

    ret: float
    length: int


class VecStep(NamedTuple):
    """What one step of every env gave (:meth:`EnvRunner.step`); arrays are (N,)."""

    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    finished: list[Episode]
    """The episodes that ended on this step."""


class StepDecision(NamedTuple):
    """What :func:`collect_episodes` keeps with each step of a played episode
    (:attr:`vlmagent.episodes.Step.info`): the policy's decision for that env."""

    logprob: float
    value: float
    all_logprobs: torch.Tensor | None
    """(A,) every action's log-probability; None for a generating policy."""
    sample: Any
    """What a generating policy wrote (:class:`vlmagent.generation.Generated`); None for
    the other policies."""


def _fingerprint(obs: dict[str, Any]) -> str:
    h = hashlib.sha1()
    for key in sorted(obs):
        value = obs[key]
        h.update(key.encode())
        h.update(
            value.encode() if isinstance(value, str) else np.ascontiguousarray(value).tobytes()
        )
    return h.hexdigest()


def _single(obs: Obs, i: int) -> dict[str, Any]:
    return {k: v[i] for k, v in obs.items()}


class EnvRunner:
    """A SyncVectorEnv with episode bookkeeping and an exact, replay-based state.

    ``next_obs`` is the batched observation the next action is taken from; ``next_done``
    (N,) says which envs finished on the last step, i.e. whose next step is gymnasium's
    autoreset step (action ignored, reward 0).
    """

    def __init__(self, envs: gym.vector.SyncVectorEnv, seeds: Sequence[int]) -> None:
        if envs.autoreset_mode != gym.vector.AutoresetMode.NEXT_STEP:
            raise ValueError("EnvRunner needs a vector env with next-step autoreset")
        self.envs = envs
        self.num_envs = envs.num_envs
        self.seeds = [int(s) for s in seeds]
        self.next_obs, _ = envs.reset(seed=self.seeds)
        self.next_done = np.zeros(self.num_envs, dtype=bool)
        self.ep_return = np.zeros(self.num_envs, dtype=np.float64)
        self.ep_length = np.zeros(self.num_envs, dtype=np.int64)
        # How each env's current episode began, and how the next one will.
        self._start: list[dict[str, Any]] = [{"seed": s} for s in self.seeds]
        self._next_start: list[dict[str, Any] | None] = [None] * self.num_envs
        self._actions: list[list[int]] = [[] for _ in range(self.num_envs)]

    def step(self, actions: np.ndarray) -> VecStep:
        """Step all envs; returns their rewards and done flags, and the finished episodes."""
        autoreset = self.next_done.copy()
        obs, rewards, terminated, truncated, _info = self.envs.step(actions)
        finished: list[Episode] = []
        for i in range(self.num_envs):
            if autoreset[i]:
                # This step reset env i; its action was ignored.
                self._start[i] = self._next_start[i]
                self._next_start[i] = None
                self._actions[i] = []
                continue
            self._actions[i].append(int(actions[i]))
            self.ep_return[i] += float(rewards[i])
            self.ep_length[i] += 1
            if terminated[i] or truncated[i]:
                finished.append(Episode(float(self.ep_return[i]), int(self.ep_length[i])))
                self.ep_return[i] = 0.0
                self.ep_length[i] = 0
                # The autoreset on the next step draws the new episode from this state.
                rng = self.envs.envs[i].unwrapped.np_random
                self._next_start[i] = {"rng": copy.deepcopy(rng.bit_generator.state)}
        self.next_obs = obs
        self.next_done = np.logical_or(terminated, truncated)
        return VecStep(rewards, terminated, truncated, finished)

    def state_dict(self) -> dict[str, Any]:
        """Plain Python data (safe for ``torch.load(weights_only=True)``)."""
        return {
            "seeds": list(self.seeds),
            "start": copy.deepcopy(self._start),
            "next_start": copy.deepcopy(self._next_start),
            "actions": [list(a) for a in self._actions],
            "next_done": [bool(d) for d in self.next_done],
            "ep_return": [float(r) for r in self.ep_return],
            "ep_length": [int(n) for n in self.ep_length],
            "fingerprints": [_fingerprint(_single(self.next_obs, i)) for i in range(self.num_envs)],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Rebuild every env's state by replaying its current episode."""
        if "start" not in state:
            raise VlmAgentError("the checkpoint was written by an episode run (a group "
                                "estimator), not a rollout run")
        if len(state["start"]) != self.num_envs:
            raise VlmAgentError(
                f"checkpoint has {len(state['start'])} envs per process, "
                f"this run has {self.num_envs}"
            )
        next_done = np.asarray(state["next_done"], dtype=bool)
        self.next_obs = _replay_into(self.envs, state["start"], state["actions"], next_done,
                                     state["fingerprints"])
        self.next_done = next_done
        self.seeds = [int(s) for s in state["seeds"]]
        self._start = copy.deepcopy(state["start"])
        self._next_start = copy.deepcopy(state["next_start"])
        self._actions = [list(a) for a in state["actions"]]
        self.ep_return = np.asarray(state["ep_return"], dtype=np.float64)
        self.ep_length = np.asarray(state["ep_length"], dtype=np.int64)

    def close(self) -> None:
        self.envs.close()


def _replay_into(venv: gym.vector.SyncVectorEnv, starts: Sequence[dict[str, Any]],
                 actions: Sequence[Sequence[int]], next_done: np.ndarray,
                 fingerprints: Sequence[str]) -> Obs:
    """Replay each env's current episode THROUGH ``venv``'s public API, so that the vector
    env ends up holding the replayed observations and pending-autoreset flags itself (no
    private attribute is written); returns the batched observation.

    1. ``venv.reset(options={"reset_mask": m})`` (gymnasium >= 1.1) restarts just the envs
       that took actions this episode, from their seed or saved RNG; each steps its actions
       but the last on the sub-env itself (``venv.envs[i]``; the vector env caches nothing
       of a sub-env but its last observation and done flag, both set again below).
    2. One ``venv.step`` with every such env's last action: the vector env records the
       observations and, from the step's terminated/truncated, which envs autoreset next
       (next-step autoreset). The envs without actions take a throwaway step here ...
    3. ... and are reset after it with another masked reset, which also clears their
       pending autoreset (an episode without actions has no pending autoreset).

    The observation fingerprints and the done flags the step returns are checked against
    the checkpoint, so an env that does not replay deterministically, or a gymnasium whose
    masked reset or autoreset behaves otherwise, fails loudly instead of resuming a
    different run (tests/test_rollout_state.py holds the exact-continuation test).
    """
    n = venv.num_envs
    playing = np.array([len(a) > 0 for a in actions], dtype=bool)
    if np.any(next_done & ~playing):
        raise VlmAgentError("the checkpoint's env state is inconsistent (an env is done "
                            "without having taken an action)")

    def masked_reset(mask: np.ndarray) -> Obs:
        seeds: list[int | None] = [None] * n
        for i in np.flatnonzero(mask):
            start = starts[i]
            if "seed" in start:
                seeds[i] = int(start["seed"])
            else:
                bit_generator = getattr(np.random, start["rng"]["bit_generator"])()
                bit_generator.state = start["rng"]
                venv.envs[i].unwrapped.np_random = np.random.Generator(bit_generator)
        obs, _ = venv.reset(seed=seeds, options={"reset_mask": mask.copy()})
        return obs

    obs: Obs | None = None
    if playing.any():
        masked_reset(playing)
        for i in np.flatnonzero(playing):
            for action in actions[i][:-1]:
                _, _, terminated, truncated, _ = venv.envs[i].step(action)
                if terminated or truncated:
                    raise VlmAgentError(f"replaying env {i} from the checkpoint ended its "
                                        "episode early (is the env deterministic given its seed?)")
        filler = next(a[-1] for a in actions if a)
        last = np.array([a[-1] if a else filler for a in actions], dtype=venv.action_space.dtype)
        obs, _, terminated, truncated, _ = venv.step(last)
        done = np.logical_or(terminated, truncated)
        wrong = np.flatnonzero(playing & (done != next_done))
        if wrong.size:
            bad = int(wrong[0])
            raise VlmAgentError(f"replaying env {bad} from the checkpoint did not reproduce "
                                "its done flag (is the env deterministic given its seed?)")
    if not playing.all():
        obs = masked_reset(~playing)
    assert obs is not None
    for i in range(n):
        if _fingerprint(_single(obs, i)) != fingerprints[i]:
            raise VlmAgentError(
                f"replaying env {i} from the checkpoint did not reproduce its observation "
                "(is the env deterministic given its seed?)"
            )
    return obs


@dataclass
class Rollout:
    """``num_steps`` steps of ``num_envs`` envs. Tensors are (T, N) on the CPU."""

    obs: dict[str, Any]
    """Per key: an ndarray (T, N, ...) or a list of T sequences of N items (text)."""
    actions: torch.Tensor
    logprobs: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    valid: torch.Tensor
    """False for gymnasium's autoreset steps (not real transitions)."""
    next_value: torch.Tensor
    """(N,) value of the observation after the last step."""
    episodes: list[Episode] = field(default_factory=list)
    action_log_probs: torch.Tensor | None = None
    """(T, N, A) log-probabilities of every action under the rollout's policy (for the
    exact KL of an update); None when not recorded."""
    groups: torch.Tensor | None = None
    """(N,) a batch of complete episodes (:func:`collect_episodes`): the group of each
    env's episode (episodes of a group start from the same seed); None for a rollout."""
    step_keys: torch.Tensor | None = None
    """(T, N) int64 hash of the env's state before each step (GiGPO's step groups)."""
    samples: list[list[Any]] | None = None
    """T lists of N: what a generating policy wrote at each step
    (:class:`vlmagent.generation.Generated`; None in padding); None for other policies."""
    invalid: torch.Tensor | None = None
    """(T, N) True where a generating policy gave no valid action (the fallback was
    taken; the reward holds ``--invalid-penalty``); None for other policies."""

    @property
    def invalid_share(self) -> float | None:
        """Invalid steps among the real ones (None: not a generating policy)."""
        if self.invalid is None:
            return None
        real = int(self.valid.sum())
        return float((self.invalid & self.valid).sum()) / real if real else 0.0

    def flat_samples(self, indices: np.ndarray) -> list[Any] | None:
        """The written outputs of flat sample ``indices`` (None without them)."""
        if self.samples is None:
            return None
        n = self.num_envs
        return [self.samples[i // n][i % n] for i in indices.tolist()]

    @property
    def steps_taken(self) -> int:
        """Real env steps in the batch (autoreset steps and padding excluded)."""
        return int(self.valid.sum())

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_envs(self) -> int:
        return int(self.actions.shape[1])

    def flat_obs(self, indices: np.ndarray) -> dict[str, Any]:
        """The batched observation of flat sample ``indices`` (index = t * N + n)."""
        out: dict[str, Any] = {}
        n = self.num_envs
        for key, value in self.obs.items():
            if isinstance(value, np.ndarray):
                flat = value.reshape(-1, *value.shape[2:])  # (T * N, ...)
                out[key] = flat[indices]
            else:
                out[key] = [value[i // n][i % n] for i in indices.tolist()]
        return out


class EpisodeRunner:
    """The envs of batches of complete episodes, for the group estimators: each batch plays
    ONE episode on each of ``num_envs`` envs, the envs of a group (``group_size``
    consecutive envs) from the same seed. Between batches no episode is running, so the
    whole state is the number of batches played (the seeds follow from it)."""

    def __init__(self, envs: Sequence[gym.Env], group_size: int, seed: int, rank: int = 0
                 ) -> None:
        if group_size < 1 or len(envs) % group_size:
            raise VlmAgentError(f"--group-size {group_size} must divide --num-envs {len(envs)}")
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.group_size = int(group_size)
        self.seed = int(seed)
        self.rank = int(rank)
        self.batches = 0

    @property
    def num_groups(self) -> int:
        return self.num_envs // self.group_size

    def next_seeds(self) -> list[int]:
        """The reset seed of each env for the next batch (advances the batch counter).
        Below 9,000,000, so never an evaluation seed (:data:`vlmagent.evaluate.EVAL_SEED_BASE`)."""
        seeds = []
        for g in range(self.num_groups):
            mix = np.random.SeedSequence([self.seed, self.rank, self.batches, g])
            seeds += [int(mix.generate_state(1)[0]) % 9_000_000] * self.group_size
        self.batches += 1
        return seeds

    def state_dict(self) -> dict[str, Any]:
        return {"episode_batches": self.batches, "group_size": self.group_size}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "episode_batches" not in state:
            raise VlmAgentError("the checkpoint was written by a rollout run, not an episode run")
        self.batches = int(state["episode_batches"])

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _state_hash(key: bytes) -> int:
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), "little", signed=True)


def collect_episodes(agent: Agent, runner: EpisodeRunner, state_keys: bool = False,
                     invalid_penalty: float = 0.0) -> Rollout:
    """One complete episode per env (:class:`EpisodeRunner`), laid out as a (T, N) rollout
    with T the longest episode: env n's episode in column n, ``valid`` False after it ends
    (an env that finished is not stepped or scored any more). ``state_keys``: also record
    each step's state hash (``step_keys``). A generating policy's invalid steps get
    ``invalid_penalty`` off their reward (the episode's return stays the env's)."""
    from vlmagent.episodes import play_episodes

    seeds = runner.next_seeds()

    def decide(batch: dict[str, Any], running: list[int]) -> tuple[Any, list[StepDecision]]:
        d = agent.decide(batch)
        all_lp = None if d.all_logprobs is None else d.all_logprobs.float().cpu()
        return d.actions.cpu().tolist(), [
            StepDecision(float(d.logprobs[i]), float(d.values[i]),
                         None if all_lp is None else all_lp[i],
                         None if d.samples is None else d.samples[i])
            for i in range(len(running))]

    key = (lambda env: env.get_wrapper_attr("state_key")()) if state_keys else None
    played = play_episodes(runner.envs, seeds, decide, label=key)
    n, t_max = runner.num_envs, max(ep.length for ep in played)
    first_decision: StepDecision = played[0].steps[0].info
    writes = first_decision.sample is not None
    num_actions = 0 if writes else first_decision.all_logprobs.numel()
    actions = torch.zeros(t_max, n, dtype=torch.long)
    logprobs, values, rewards = (torch.zeros(t_max, n) for _ in range(3))
    terminated = torch.zeros(t_max, n, dtype=torch.bool)
    truncated = torch.zeros(t_max, n, dtype=torch.bool)
    valid = torch.zeros(t_max, n, dtype=torch.bool)
    keys = torch.zeros(t_max, n, dtype=torch.long)
    all_logprobs = torch.zeros(t_max, n, num_actions)
    first = played[0].steps[0].obs
    images = np.zeros((t_max, n, *np.asarray(first["image"]).shape), dtype=np.uint8)
    texts = [[""] * n for _ in range(t_max)]
    samples: list[list[Any]] = [[None] * n for _ in range(t_max)]
    invalid = torch.zeros(t_max, n, dtype=torch.bool)
    for col, ep in enumerate(played):
        for t, st in enumerate(ep.steps):
            decision: StepDecision = st.info
            actions[t, col] = st.action
            logprobs[t, col], values[t, col] = decision.logprob, decision.value
            rewards[t, col] = st.reward
            if decision.sample is not None and not decision.sample.valid:
                invalid[t, col] = True
                rewards[t, col] -= invalid_penalty
            terminated[t, col], truncated[t, col] = st.terminated, st.truncated
            valid[t, col] = True
            if decision.all_logprobs is not None:
                all_logprobs[t, col] = decision.all_logprobs
            samples[t][col] = decision.sample
            images[t, col] = st.obs["image"]
            texts[t][col] = st.obs["text"]
            if st.label is not None:
                keys[t, col] = _state_hash(st.label)
    groups = torch.arange(n) // runner.group_size
    return Rollout(
        obs={"image": images, "text": texts}, actions=actions, logprobs=logprobs,
        values=values, rewards=rewards, terminated=terminated, truncated=truncated,
        valid=valid, next_value=torch.zeros(n),
        episodes=[Episode(ep.ret, ep.length) for ep in played],
        action_log_probs=None if writes else all_logprobs, groups=groups,
        step_keys=keys if state_keys else None,
        samples=samples if writes else None, invalid=invalid if writes else None,
    )


def collect_rollout(agent: Agent, runner: EnvRunner, num_steps: int,
                    invalid_penalty: float = 0.0) -> Rollout:
    """Run ``num_steps`` steps of every env with ``agent.decide`` (sampling). A generating
    policy's invalid steps get ``invalid_penalty`` off their reward (the episodes'
    returns stay the env's)."""
    n = runner.num_envs
    first_done = torch.as_tensor(runner.next_done.copy())
    obs_steps: list[Obs] = []
    actions = torch.zeros(num_steps, n, dtype=torch.long)
    logprobs = torch.zeros(num_steps, n)
    values = torch.zeros(num_steps, n)
    rewards = torch.zeros(num_steps, n)
    terminated = torch.zeros(num_steps, n, dtype=torch.bool)
    truncated = torch.zeros(num_steps, n, dtype=torch.bool)
    episodes: list[Episode] = []
    all_logprobs: list[torch.Tensor] = []
    samples: list[list[Any]] = []
    invalid = torch.zeros(num_steps, n, dtype=torch.bool)
    for step in range(num_steps):
        threads.adapt()
        obs = runner.next_obs
        obs_steps.append(obs)
        d = agent.decide(obs)
        if d.all_logprobs is not None:
            all_logprobs.append(d.all_logprobs.float().cpu())
        if d.samples is not None:
            samples.append(list(d.samples))
            # An autoreset step ignores its action: not an invalid step of the env's.
            invalid[step] = d.invalid & ~torch.as_tensor(runner.next_done)
        actions[step] = d.actions.cpu()
        logprobs[step] = d.logprobs.float().cpu()
        values[step] = d.values.float().cpu()
        stepped = runner.step(d.actions.cpu().numpy())
        rewards[step] = torch.as_tensor(stepped.rewards, dtype=torch.float32)
        rewards[step] -= invalid_penalty * invalid[step].float()
        terminated[step] = torch.as_tensor(stepped.terminated)
        truncated[step] = torch.as_tensor(stepped.truncated)
        episodes.extend(stepped.finished)
    next_value = agent.value(runner.next_obs)
    stacked: dict[str, Any] = {}
    for key in obs_steps[0]:
        first = obs_steps[0][key]
        if isinstance(first, np.ndarray):
            stacked[key] = np.stack([o[key] for o in obs_steps])  # (T, N, ...)
        else:
            stacked[key] = [list(o[key]) for o in obs_steps]
    return Rollout(
        obs=stacked,
        actions=actions,
        logprobs=logprobs,
        values=values,
        rewards=rewards,
        terminated=terminated,
        truncated=truncated,
        valid=valid_mask(terminated, truncated, first_done),
        next_value=next_value.float().cpu(),
        episodes=episodes,
        action_log_probs=torch.stack(all_logprobs) if all_logprobs else None,  # (T, N, A)
        samples=samples or None,
        invalid=invalid if samples else None,
    )
