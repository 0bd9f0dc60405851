"""PPO hyperparameters: frozen dataclasses by concern, and named presets per agent kind.

The settings are declared in one small dataclass per concern (:class:`RolloutSettings`,
:class:`AdvantageSettings`, :class:`LossSettings`, :class:`OptimizerSettings`,
:class:`EvalSettings`, :class:`CheckpointSettings`), each checking its own fields.
:class:`PPOConfig` inherits them all, so every setting stays a flat attribute
(``config.lr``), ``PPOConfig(**flat)`` / :meth:`PPOConfig.to_dict` keep the flat keys a
run's config.json has always stored, and the CLI's option names do not change; it adds
the checks that span concerns.

Configs are never mutated at run time: derive variants with ``dataclasses.replace``
(which re-runs every check). Step counts (``total_steps``, ``eval_every``,
``checkpoint_every``) are environment steps summed over all envs and all processes,
CleanRL's ``global_step``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from vlmagent.errors import VlmAgentError
from vlmagent.settings import cli, section


class _Checked:
    """Validation of a settings dataclass: every float field finite, then the ``_check``
    of each class in the MRO that declares one, bases first (so a composed config checks
    each concern, then what spans them)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise VlmAgentError(f"{f.name} must be a finite number, not {value}")
        for klass in reversed(type(self).__mro__):
            check = klass.__dict__.get("_check")
            if check is not None:
                check(self)

    def _at_least_one(self, *names: str) -> None:
        for name in names:
            if int(getattr(self, name)) < 1:
                raise VlmAgentError(f"{name} must be at least 1, not {getattr(self, name)}")

    def _not_negative(self, *names: str) -> None:
        for name in names:
            if int(getattr(self, name)) < 0:
                raise VlmAgentError(f"{name} must not be negative, not {getattr(self, name)}")

    def _positive(self, *names: str) -> None:
        for name in names:
            if getattr(self, name) <= 0:
                raise VlmAgentError(f"{name} must be positive, not {getattr(self, name)}")


@section("rollout")
@dataclass(frozen=True, kw_only=True)
class RolloutSettings(_Checked):
    """The run's budget and the rollouts it is collected in."""

    total_steps: int = 100_000
    """Environment steps to train for (all envs, all processes)."""
    num_envs: int = 8
    """Parallel envs per process (one SyncVectorEnv)."""
    num_steps: int = 128
    """Steps per env in one rollout; a rollout has ``num_envs * num_steps`` samples."""
    seed: int = field(default=1, metadata=cli("--seed", "-s"))
    """Seed of torch/numpy/random and of the env resets (``seed + i`` for env i)."""
    invalid_penalty: float = 0.0
    """``--policy generate``: subtracted from the reward of an invalid step (an output
    with no valid action; the env took the fallback action). Training only: returns
    and evaluations report the env's own reward."""

    def _check(self) -> None:
        self._at_least_one("total_steps", "num_envs", "num_steps")
        self._not_negative("seed")
        if not float(self.invalid_penalty) >= 0 or self.invalid_penalty == float("inf"):
            raise VlmAgentError("invalid_penalty must be a finite number >= 0, not "
                                f"{self.invalid_penalty}")

    @property
    def batch_size(self) -> int:
        """Samples per rollout in one process (a batch of episodes: about ``num_envs``
        times the mean episode length)."""
        return self.num_envs * self.num_steps


@section("advantages")
@dataclass(frozen=True, kw_only=True)
class AdvantageSettings(_Checked):
    """How returns and advantages are estimated from a rollout."""

    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    advantage: str = "gae"
    """The advantage estimator: ``gae`` (the value head as baseline), or a critic-free
    group estimator on batches of complete episodes, ``group_size`` envs of a group
    starting from one seed: ``grpo``, ``rloo`` or ``gigpo`` (see
    :mod:`vlmagent.ppo.advantages`)."""
    group_size: int = 8
    """Group estimators: envs per group (they reset from the same seed); must divide
    ``num_envs`` and be at least 2."""
    step_weight: float = 1.0
    """``gigpo``: weight of the step part (same-state comparisons) beside the episode part."""
    group_scale: bool = True
    """Group estimators: divide by the group's std (GRPO); off: the raw differences
    (Dr. GRPO)."""
    episode_mean: bool = True
    """Group estimators: every episode weighs the same in the loss (a step of a length-L
    episode weighs 1/L), so long failed episodes do not dominate it."""
    drop_zero_groups: bool = True
    """Group estimators: leave a group whose advantages are all 0 out of the update (it
    carries no signal; its samples would only add entropy and noise steps)."""
    bootstrap_truncation: bool = False
    """Bootstrap a time-limit truncation from the value of the final observation (SB3)
    instead of ending the return there (CleanRL). Off: in these tasks the time limit is
    part of the task (a timeout fails the episode, the reward shrinks with time) and the
    observation does not show the time left, so a bootstrapped timeout looks as good as
    an average state and PPO learns to wander until the limit."""

    def _check(self) -> None:
        from vlmagent.ppo.advantages import ESTIMATORS

        if not 0 <= self.gamma <= 1 or not 0 <= self.gae_lambda <= 1:
            raise VlmAgentError("gamma and gae_lambda must be in [0, 1]")
        if self.advantage not in ESTIMATORS:
            raise VlmAgentError(f"unknown advantage estimator {self.advantage!r}; choose "
                                f"{', '.join(ESTIMATORS)}")
        if ESTIMATORS[self.advantage].episodes and self.group_size < 2:
            raise VlmAgentError(f"--advantage {self.advantage} compares the episodes of a "
                                f"group: --group-size must be at least 2, not "
                                f"{self.group_size}")
        if self.step_weight < 0:
            raise VlmAgentError(f"step_weight must not be negative, not {self.step_weight}")

    @property
    def estimator(self) -> Any:
        """The advantage estimator's record (:data:`vlmagent.ppo.advantages.ESTIMATORS`)."""
        from vlmagent.ppo.advantages import ESTIMATORS

        return ESTIMATORS[self.advantage]


@section("loss")
@dataclass(frozen=True, kw_only=True)
class LossSettings(_Checked):
    """The terms of the PPO loss and their weights."""

    clip_coef: float = 0.2
    """Surrogate clipping range (also the value clipping range)."""
    clip_vloss: bool = True
    """Clip the value loss around the rollout's values (PPO2)."""
    ent_coef: float = 0.01
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    kl_coef: float = 0.0
    """Weight of the exact KL(rollout policy || current policy) over every action in the
    loss (a soft trust region)."""
    max_kl: float | None = None
    """Stop an update as soon as a minibatch's exact KL from the rollout's policy exceeds
    this (that minibatch's step is not taken)."""
    norm_adv: bool = True
    """Normalize advantages (zero mean, unit std)."""
    norm_adv_scope: str = "minibatch"
    """Where advantages are normalized: per ``minibatch`` (CleanRL) or once over the
    whole ``batch`` (the rollout's real transitions). With small minibatches and sparse
    rewards, per-minibatch normalization scales a minibatch without any episode outcome
    (pure noise) up to the same size as one that holds the outcomes."""

    def _check(self) -> None:
        self._positive("clip_coef")
        if self.norm_adv_scope not in ("minibatch", "batch"):
            raise VlmAgentError(
                f"norm_adv_scope must be 'minibatch' or 'batch', not {self.norm_adv_scope!r}"
            )
        if self.kl_coef < 0 or (self.max_kl is not None and self.max_kl <= 0):
            raise VlmAgentError("kl_coef must not be negative and max_kl must be positive")
        if self.ent_coef < 0 or self.vf_coef < 0:
            raise VlmAgentError("ent_coef and vf_coef must not be negative")


@section("optimization")
@dataclass(frozen=True, kw_only=True)
class OptimizerSettings(_Checked):
    """How each rollout is turned into optimizer steps."""

    update_epochs: int = 4
    """Passes over each rollout."""
    num_minibatches: int = 4
    """Minibatches per epoch; one optimizer step each."""
    grad_accum: int = 1
    """Minibatches whose gradients are averaged before one optimizer step (as
    Accelerate's gradient accumulation; the paper uses 4)."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip over all trained parameters."""
    clip_per_group: bool = False
    """Clip the gradient norm of each optimizer group ("policy", "head", "value") separately
    instead of globally, so the value head's gradient cannot shrink the policy's step."""
    target_kl: float | None = None
    """Stop the epochs of an update early once the mean approx KL exceeds this."""
    lr: float = 1e-4
    """Learning rate of the "policy" group (LoRA adapters / CNN trunk and actor)."""
    value_lr: float = 1e-4
    """Learning rate of the "value" group (value head / critic)."""
    head_lr: float = 1e-3
    """Learning rate of the "head" group (the VLM's policy head, ``--policy-head``)."""
    adam_eps: float = 1e-5
    """Adam epsilon (CleanRL's 1e-5, not PyTorch's 1e-8)."""
    anneal_lr: bool = True
    """Decay every group's learning rate (policy, value, head) linearly to 0 over the run."""

    def _check(self) -> None:
        self._at_least_one("update_epochs", "num_minibatches", "grad_accum")
        self._positive("lr", "value_lr", "head_lr", "max_grad_norm")


@section("evaluation")
@dataclass(frozen=True, kw_only=True)
class EvalSettings(_Checked):
    """Evaluations on held-out seeds during and after training."""

    eval_every: int = 0
    """Evaluate every this many steps on held-out seeds (0: never)."""
    eval_episodes: int = 10
    """Episodes per periodic evaluation."""
    probe_states: int = 32
    """Held-out states on which every update measures how far the policy has moved from
    its start (``probe_kl``, exact) and its entropy (``probe_entropy``); 0: none."""
    eval_seed: int = 0
    """Seed of the periodic evaluations; ``vlmagent.evaluate`` derives held-out env seeds
    from it, disjoint from the training seeds."""
    eval_greedy: bool = False
    """Evaluate with the most likely action instead of sampling."""
    final_eval_episodes: int = 20
    """Held-out episodes on which the final policy is compared with the policy training
    started from (zero-shot for the VLM, random for the CNN) at the end of the run, the
    same episodes for both (0: skip). Written to ``heldout.json``."""

    def _check(self) -> None:
        self._not_negative("eval_every", "eval_episodes", "final_eval_episodes", "eval_seed")
        if self.eval_every > 0 and self.eval_episodes < 1:
            raise VlmAgentError("eval_episodes must be at least 1 when evaluating (eval_every > 0)")


@section("checkpoints")
@dataclass(frozen=True, kw_only=True)
class CheckpointSettings(_Checked):
    """When the run saves resumable checkpoints."""

    checkpoint_every: int = 0
    """Save ``checkpoints/step-N/`` every this many steps (0: only the final one)."""

    def _check(self) -> None:
        self._not_negative("checkpoint_every")


# The bases in reverse: dataclass fields (the flat dict, the CLI options) come in the order
# rollout, advantages, loss, optimization, evaluation, checkpoints.
@dataclass(frozen=True, kw_only=True)
class PPOConfig(CheckpointSettings, EvalSettings, OptimizerSettings, LossSettings,
                AdvantageSettings, RolloutSettings):
    """Everything the PPO loop needs besides the agent and the env: the settings of every
    concern as flat attributes, and the checks between concerns."""

    def _check(self) -> None:
        # What the batches' source needs (a rollout's minibatches, an episode batch's groups).
        from vlmagent.ppo.sources import source_type

        source_type(self).check(self)

    def to_dict(self) -> dict[str, Any]:
        """Every setting under its field name (a flat dict: a run's config.json "ppo")."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PPOConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error (a newer config file)."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise VlmAgentError(f"unknown PPO config keys: {', '.join(unknown)}")
        return cls(**data)


#: The paper's settings (Bonetta et al. 2024) for the VLM agent.
_PAPER = PPOConfig(
    total_steps=400_000,
    num_envs=4,
    num_steps=128,
    gamma=0.99,
    gae_lambda=0.95,
    clip_coef=0.1,
    update_epochs=1,
    num_minibatches=128,
    grad_accum=4,
    ent_coef=0.01,
    vf_coef=0.5,
    max_grad_norm=0.5,
    lr=1e-5,
    value_lr=1e-5,
    anneal_lr=False,
)

PRESETS: dict[str, dict[str, PPOConfig]] = {
    "vlm": {
        "paper": _PAPER,
        # CPU-sized for the bundled model: 8 envs scored in one batch (the rollout costs
        # 15-30% less per state than with 4, measured: the tiny model is overhead-bound), an update
        # every 256 steps in 8 minibatches of 32 (the update is compute-bound: bigger
        # minibatches are not faster); larger learning rates than the paper's because
        # the run is 100x shorter and the value head starts from scratch. At lr 2e-4 the
        # policy hardly moved (approx KL ~1e-5 per update); 1e-3 gives ~1e-4..1e-3 and,
        # on FrozenLake at 8k steps, 0.70 vs 0.65 (40 eval episodes).
        # Also each group's gradient clipped on its own (issue 11's diagnostics: the value
        # head's gradient set the global clip), Adam eps 1e-8 (1e-5 was above most of
        # LoRA-B's gradient entries there), a small entropy bonus, and the value head on a
        # detached hidden state (AGENT_PRESETS). bench/learning.py, 100 paired episodes,
        # GoToRedBallGrey at 8k steps: the old preset lost 0.070 against zero-shot
        # (t -2.0), this one +0.008 (t 0.2).
        "default": dataclasses.replace(
            _PAPER,
            total_steps=4096,
            num_envs=8,
            num_steps=32,
            num_minibatches=8,
            grad_accum=1,
            # 3e-3 with the adapters on the top layer only (AGENT_PRESETS): the policy
            # moves as far per update as with 1e-3 on every layer (exact KL, median over
            # a run: 1.1e-4 against 8.6e-5; 1e-3 on the top layer: 8e-6, "hardly moved").
            lr=3e-3,
            value_lr=5e-4,
            # Annealed to 0 over the run, as CleanRL's: at a constant 3e-3 the native-action
            # GoToRedBallGrey policy peaked at 32k steps and fell back (the exact KL from the
            # start jumping from 0.9 to 3-6 after 65k); annealed, 131k steps, 3 seeds x 100
            # paired episodes: README, "Where the prior is wrong".
            anneal_lr=True,
            # The policy head (AGENT_PRESETS): 1e-3 let it drift (MiniGrid native actions,
            # 32k steps: the exact KL from the start grew to 3.4 while the return fell), 1e-4
            # learned half as fast as 3e-4 (README, "Why the policy could not be moved").
            head_lr=3e-4,
            clip_per_group=True,
            adam_eps=1e-8,
            ent_coef=0.001,
        ),
    },
    "cnn": {
        # CleanRL's ppo.py defaults with the lr 1e-4 and 100k steps.
        "default": PPOConfig(),
        # The paper's PPO settings with the CNN baseline's learning rate.
        "paper": dataclasses.replace(_PAPER, lr=1e-4, value_lr=1e-4),
    },
}
# Agents without trainable weights run the CNN's loop settings (nothing is updated).
PRESETS["random"] = PRESETS["cnn"]


#: Agent settings that come with a preset (fields of the agent's config, e.g.
#: ``VLMConfig``); options the user gives win over them. ``paper`` keeps the paper's.
AGENT_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "vlm": {
        "paper": {},
        # The value loss stays out of the adapters: its gradient through the shared trunk
        # moved the policy in directions unrelated to return (see the "default" preset).
        # Adapters on the top two layers: the top one alone cannot carry what the labels
        # ask (oracle cloning on GoToRedBallGrey, held-out states: 0.47 top layer, 0.66
        # top two, 0.68 every layer; return +0.01, +0.31, +0.32), and the update runs two
        # layers of four. The policy head, and actions the prior never heard of taken as
        # unknown (prior_cutoff): where the model's prior is wrong, PPO can still move the
        # policy (README, "Why the policy could not be moved"). 24 nats: the bundled
        # model (v5) puts every unknown native action more than 24 below the best and no
        # action of the paper's envs that far (12 took a few wrong pickups on Fetch as
        # unknown: -0.015 at the start, t -4.2; bench/priors.py). The paper preset keeps
        # every layer and plain Eq. 1.
        "default": {"detach_value": True, "lora_layers": 2, "policy_head": True,
                    "prior_cutoff": 24.0},
    },
}


def _presets(agent_kind: str) -> dict[str, PPOConfig]:
    """The presets of ``agent_kind``, or a one-line error naming the kinds that have some."""
    if agent_kind not in PRESETS:
        raise VlmAgentError(f"no PPO presets for agent kind {agent_kind!r}; known: "
                            f"{', '.join(PRESETS)}")
    return PRESETS[agent_kind]


def preset_agent_options(name: str, agent_kind: str = "vlm") -> dict[str, Any]:
    """The agent settings of preset ``name`` for ``agent_kind`` (empty when none)."""
    preset(name, agent_kind)  # an unknown kind or name is an error, not "no settings"
    return dict(AGENT_PRESETS.get(agent_kind, {}).get(name, {}))


def preset_names(agent_kind: str) -> list[str]:
    """Preset names available for ``agent_kind``."""
    return list(_presets(agent_kind))


def preset(name: str, agent_kind: str = "vlm") -> PPOConfig:
    """The named preset ("default" or "paper") for an agent kind ("vlm", "cnn", ...)."""
    table = _presets(agent_kind)
    if name not in table:
        raise VlmAgentError(
            f"unknown preset {name!r} for agent {agent_kind!r}; known: {', '.join(table)}"
        )
    return table[name]
