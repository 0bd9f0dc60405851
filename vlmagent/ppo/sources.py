"""Where PPO's batches come from: a :class:`BatchSource` holds the envs of one process,
collects one batch per update, and counts the run's budget in its own unit.

- :class:`FragmentSource`: fixed-length rollout fragments, ``num_steps`` steps of each of
  ``num_envs`` envs (:func:`~vlmagent.ppo.rollout.collect_rollout`, CleanRL's rollout,
  for GAE). The run is ``total_steps // (batch_size * world)`` updates, each counting
  ``batch_size * world`` steps, and the learning rate anneals by updates (CleanRL's frac).
- :class:`EpisodeSource`: batches of complete episodes in same-seed groups, one episode
  per env (:func:`~vlmagent.ppo.rollout.collect_episodes`), for the critic-free group
  estimators (``config.estimator.episodes``). A batch has as many steps as its episodes
  take, so the run goes by the steps taken (summed over processes) and the learning rate
  anneals by steps.

:func:`source_type` is the one place that picks between them. Each source checks the
settings it depends on (:meth:`BatchSource.check`, run by :class:`~vlmagent.ppo.config.PPOConfig`)
and writes its envs' whole state into a checkpoint (:meth:`BatchSource.state_dict`), so a
resume is exact.

A light module (the rollout code, torch and the envs are imported when a source is used),
so that the settings can check themselves against their source without loading torch.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from vlmagent.errors import VlmAgentError

if TYPE_CHECKING:
    from vlmagent.agents.base import Agent
    from vlmagent.ppo.rollout import EnvRunner, EpisodeRunner, Rollout

#: A run's ``update``, ``global_step`` and ``episodes`` (:attr:`vlmagent.ppo.run.Run.counters`).
Counters = Mapping[str, int]


class BatchSource(ABC):
    """One process's source of PPO batches for a run of ``config`` on ``world`` processes.

    Built without envs (the budget is known, and checked, before anything is started);
    :meth:`open` starts them.
    """

    def __init__(self, config: Any, world: int) -> None:
        self.config = config
        self.world = int(world)
        self.runner: EnvRunner | EpisodeRunner | None = None

    @classmethod
    @abstractmethod
    def check(cls, config: Any) -> None:
        """Raise :class:`~vlmagent.errors.VlmAgentError` on settings this source cannot use."""

    @abstractmethod
    def open(self, env_name: str, env_options: dict[str, Any], rank: int,
             start_seeds: list[int]) -> None:
        """Start this process's envs (``start_seeds``: one reset seed per env)."""

    @abstractmethod
    def collect(self, agent: Agent) -> Rollout:
        """One batch, collected with ``agent``'s policy."""

    @property
    @abstractmethod
    def planned_steps(self) -> int:
        """The env steps (all processes) the run will have taken when it is finished."""

    @abstractmethod
    def finished(self, counters: Counters) -> bool:
        """Whether the run's budget is spent."""

    @abstractmethod
    def counted_steps(self, steps_taken: int) -> int:
        """The global steps one update counts, of which this process took ``steps_taken``
        (every process calls this once per update)."""

    @abstractmethod
    def lr_fraction(self, update: int, global_step: int) -> float:
        """The annealed learning rate's share of the configured one (the schedule's
        ``update``, the run's ``global_step``)."""

    def advance(self, counters: dict[str, int], steps_taken: int) -> None:
        """Count one update, of which this process took ``steps_taken`` env steps."""
        counters["global_step"] += self.counted_steps(steps_taken)
        counters["update"] += 1

    def resumed(self, counters: Counters, saved_world: int) -> dict[str, int]:
        """A checkpoint's ``counters`` (written by ``saved_world`` processes) as this run
        goes on from them."""
        return dict(counters)

    def state_dict(self) -> dict[str, Any]:
        """The envs' whole state (plain Python data)."""
        return self._envs.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._envs.load_state_dict(state)

    def close(self) -> None:
        if self.runner is not None:
            self.runner.close()

    @property
    def _envs(self) -> Any:
        if self.runner is None:
            raise RuntimeError("the batch source's envs are not open (call open first)")
        return self.runner


class FragmentSource(BatchSource):
    """Rollout fragments of ``num_steps`` steps of each env (a vector env that runs on
    across fragments), for GAE."""

    def __init__(self, config: Any, world: int) -> None:
        super().__init__(config, world)
        self.num_updates = config.total_steps // (config.batch_size * self.world)
        if self.num_updates < 1:
            raise VlmAgentError(
                f"total steps {config.total_steps} is less than one update "
                f"({config.num_envs} envs x {config.num_steps} steps x {self.world} processes)")

    @classmethod
    def check(cls, config: Any) -> None:
        if config.batch_size < 2 * config.num_minibatches:
            raise VlmAgentError(
                f"{config.num_minibatches} minibatches of a {config.batch_size}-sample rollout "
                "leave fewer than 2 samples each (their normalized advantages are 0); "
                "use fewer --num-minibatches or more --num-envs / --num-steps"
            )

    def open(self, env_name: str, env_options: dict[str, Any], rank: int,
             start_seeds: list[int]) -> None:
        from vlmagent.envs import make_vec_env
        from vlmagent.ppo.rollout import EnvRunner

        self.runner = EnvRunner(make_vec_env(env_name, self.config.num_envs,
                                             seed=start_seeds[0], **env_options), start_seeds)

    def collect(self, agent: Agent) -> Rollout:
        from vlmagent.ppo.rollout import collect_rollout

        return collect_rollout(agent, self._envs, self.config.num_steps,
                               self.config.invalid_penalty)

    @property
    def planned_steps(self) -> int:
        return self.num_updates * self.config.batch_size * self.world

    def finished(self, counters: Counters) -> bool:
        return counters["update"] >= self.num_updates

    def counted_steps(self, steps_taken: int) -> int:
        return int(self.config.batch_size * self.world)

    def lr_fraction(self, update: int, global_step: int) -> float:
        return max(0.0, 1.0 - update / self.num_updates)  # CleanRL's 1 - (update - 1) / n

    def resumed(self, counters: Counters, saved_world: int) -> dict[str, int]:
        counters = dict(counters)
        if saved_world != self.world:
            # Another number of processes: count updates by steps (not exact any more).
            counters["update"] = counters["global_step"] // (self.config.batch_size * self.world)
        counters["update"] = min(counters["update"], self.num_updates)
        return counters


class EpisodeSource(BatchSource):
    """Batches of one complete episode per env, ``group_size`` consecutive envs of a group
    from the same seed, for the group estimators."""

    @classmethod
    def check(cls, config: Any) -> None:
        if config.num_envs % config.group_size:
            raise VlmAgentError(f"--group-size {config.group_size} must divide --num-envs "
                                f"{config.num_envs}")

    def open(self, env_name: str, env_options: dict[str, Any], rank: int,
             start_seeds: list[int]) -> None:
        # The seeds of each batch follow from (seed, rank, batches played): none given here.
        from vlmagent.envs import make_env
        from vlmagent.ppo.rollout import EpisodeRunner

        envs = [make_env(env_name, **env_options) for _ in range(self.config.num_envs)]
        self.runner = EpisodeRunner(envs, self.config.group_size, self.config.seed, rank)

    def collect(self, agent: Agent) -> Rollout:
        from vlmagent.ppo.rollout import collect_episodes

        return collect_episodes(agent, self._envs, state_keys=self.config.advantage == "gigpo",
                                invalid_penalty=self.config.invalid_penalty)

    @property
    def planned_steps(self) -> int:
        return int(self.config.total_steps)

    def finished(self, counters: Counters) -> bool:
        return counters["global_step"] >= self.config.total_steps

    def counted_steps(self, steps_taken: int) -> int:
        from vlmagent.ppo.distributed import sum_over_processes

        return int(sum_over_processes(steps_taken, self.world))

    def lr_fraction(self, update: int, global_step: int) -> float:
        return max(0.0, 1.0 - global_step / self.config.total_steps)


def source_type(config: Any) -> type[BatchSource]:
    """The source of ``config``'s batches: complete episodes for a group estimator,
    rollout fragments otherwise."""
    return EpisodeSource if config.estimator.episodes else FragmentSource
