"""`vlmagent compare --env ...`: run the paper's grid (envs x agents x seeds), then compare.

Layout under the output folder: ``ENV/AGENT-seedS/`` per cell, where AGENT is ``vlm``
and ``cnn`` (PPO train runs: config.json, metrics.jsonl, checkpoints) or ``zeroshot`` and
``random`` (result.json). Each finished train run is also evaluated, its ``final/`` policy
on the same episodes (same env seeds) as the zero-shot and random cells of that seed, in
``ENV/AGENT-eval-seedS/result.json`` (``VLM-PPO (eval)`` in the table): the like-for-like
comparison of all four agents, where the training curve's last points are few, noisy
episodes of a policy that was still changing.

What is already there is reused: a train run with a ``final/`` checkpoint is skipped (and
evaluated if its result is missing), one without is resumed exactly from its latest
checkpoint (or restarted if it never wrote one), a result.json is skipped. So an
interrupted grid continues where it stopped.

With ``record=N`` the evaluation of each env and agent's first seed also keeps its first N
episodes step by step, as the episode viewer's page ``episodes.html`` beside its
result.json (:data:`EPISODES_PAGE`); ``compare --html`` links them. A cell evaluated before
(or without) it has no page: the grid does not re-evaluate a finished cell for one.

Each cell is made with the same library calls as ``vlmagent train`` / ``vlmagent
zeroshot`` (:mod:`vlmagent.runs`): the grid adds no training logic of its own.
:func:`run_grid` is the whole loop with its interrupt policy; the CLI only draws its
progress (:class:`GridProgress`).
"""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from vlmagent.agents import kind_options
from vlmagent.agents.lineup import GRID_AGENTS, GridAgent
from vlmagent.errors import RunInUse, VlmAgentError
from vlmagent.rundir import EPISODES_PAGE, RESULT, RunDir, has_result


@dataclass(frozen=True)
class Cell:
    """One run of the grid."""

    env: str
    agent: str
    seed: int
    path: Path

    @property
    def record(self) -> GridAgent:
        """The cell's grid agent (:data:`~vlmagent.agents.lineup.GRID_AGENTS`)."""
        return GRID_AGENTS[self.agent]

    @property
    def kind(self) -> str:
        """The agent kind of the cell (``vlm`` for every VLM cell)."""
        return self.record.kind

    @property
    def policy(self) -> dict[str, str]:
        """The VLM policy option of the cell (``generate`` for the ``-gen`` agents)."""
        return self.record.options

    @property
    def trains(self) -> bool:
        """PPO trains this cell's agent (``zeroshot`` is the VLM without training)."""
        return self.record.trains

    @property
    def eval_path(self) -> Path:
        """Train cells: the folder of the final policy's evaluation result."""
        return self.path.parent / f"{self.agent}-eval-seed{self.seed}"

    def state(self) -> str:
        """``done``, ``evaluate`` (trained, final policy not evaluated yet), ``resume`` (a
        train run with checkpoints but no final), or ``new``."""
        if self.trains:
            run = RunDir(self.path)
            if run.has_final:
                return "done" if has_result(self.eval_path) else "evaluate"
            return "resume" if run.has_checkpoint else "new"
        return "done" if has_result(self.path) else "new"


CHECKPOINTS_PER_RUN = 16
"""A grid's train cell saves a resumable checkpoint every 1/16 of its budget (unless
``ppo_overrides`` sets ``checkpoint_every``), so a grid killed without warning (a machine or
session going away: no SIGTERM, no last checkpoint) loses at most that much of a cell."""


def plan(out: Path, envs: Sequence[str], agents: Sequence[str], seeds: int) -> list[Cell]:
    """The grid's cells, envs outermost; seeds are 1..N (PPO's default seed is 1)."""
    from vlmagent.envs import resolve

    bad = [a for a in agents if a not in GRID_AGENTS]
    if bad:
        raise VlmAgentError(
            f"unknown agents {', '.join(bad)}; choose from {', '.join(GRID_AGENTS)}"
        )
    if not agents:
        raise VlmAgentError("--agents is empty")
    if seeds < 1:
        raise VlmAgentError(f"--seeds must be at least 1, not {seeds}")
    names = [resolve(e)[1] for e in envs]
    return [
        Cell(env, agent, s, out / env.replace("/", "_") / f"{agent}-seed{s}")
        for env in names
        for agent in agents
        for s in range(1, seeds + 1)
    ]


def run_cell(
    cell: Cell,
    *,
    total_steps: int,
    episodes: int,
    model: str | None,
    preset: str = "default",
    env_options: dict[str, Any] | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    on_episode: Callable[[int, float, int], None] | None = None,
    ppo_overrides: dict[str, Any] | None = None,
    vlm_options: dict[str, Any] | None = None,
    record: int = 0,
) -> Any:
    """Make one cell (whatever :meth:`Cell.state` says is missing). ``ppo_overrides``: PPO
    settings of the train cells beyond the preset's (e.g. ``checkpoint_every``);
    ``vlm_options``: VLM settings of the VLM cells beyond the preset's; ``record``: episodes
    of a seed-1 cell's evaluation kept as its :data:`EPISODES_PAGE`."""
    from vlmagent import runs

    env_opts = dict(env_options or {})

    def page(folder: Path) -> dict[str, Any]:
        """The episode-page arguments of an evaluation written to ``folder``."""
        if record <= 0 or cell.seed != 1:
            return {}
        folder.mkdir(parents=True, exist_ok=True)  # the page's path is checked before the run
        return {"html": folder / EPISODES_PAGE, "html_episodes": record,
                "html_title": f"{cell.env}: {cell.agent}, seed {cell.seed}"}

    state = cell.state()
    if state == "done":
        return None
    # The options of the cell's kind: the VLM settings for a VLM cell, none for the others.
    given = {"vlm": {**(vlm_options or {}), **({"model": model} if model else {}),
                     **cell.policy}}
    options = kind_options(cell.kind, given)
    if cell.trains:
        result = None
        if state == "resume":
            result = runs.continue_training(cell.path, total_steps=total_steps,
                                            on_update=on_update)
        elif state == "new":
            if cell.path.exists():  # a run that died before its first checkpoint: start over
                holder = _holder(cell)
                if holder is not None:  # ... unless it is alive, before its first checkpoint
                    raise RunInUse(f"{cell.path} is in use by a running training (pid "
                                   f"{holder})")
                shutil.rmtree(cell.path)
            config = runs.ppo_config(
                cell.kind, preset,
                {"checkpoint_every": max(1, total_steps // CHECKPOINTS_PER_RUN),
                 **(ppo_overrides or {}), "total_steps": total_steps, "seed": cell.seed},
            )
            result = runs.start_training(
                cell.kind,
                cell.env,
                config,
                cell.path,
                env_options=env_opts,
                agent_options=runs.agent_options(cell.kind, preset, options),
                on_update=on_update,
            )
        if result is not None and result.interrupted:
            return result  # interrupted: no final policy to evaluate yet
        final = RunDir(cell.path).final
        agent, info = runs.load_for_eval(final)
        return runs.evaluate_to_result(
            agent, cell.env, cell.eval_path, kind="eval", episodes=episodes, seed=cell.seed,
            env_options=dict(info.get("env_options") or env_opts), on_episode=on_episode,
            extra={"checkpoint": str(final.resolve()), "global_step": info.get("global_step")},
            **page(cell.eval_path),
        ).row
    agent = runs.build_agent(cell.kind, cell.env, env_opts, options, cell.seed)
    # Zero-shot is the VLM's starting policy (no adapters, no policy head or its mixture);
    # an agent without one (random) is evaluated as it is.
    start = agent.starting_policy()
    with start if start is not None else contextlib.nullcontext():
        return runs.evaluate_to_result(
            agent, cell.env, cell.path, kind="zeroshot", episodes=episodes, seed=cell.seed,
            env_options=env_opts, on_episode=on_episode, **page(cell.path),
        ).row


class GridProgress(Protocol):
    """What :func:`run_grid` reports as it goes (the CLI draws progress bars from it)."""

    def planned(self, cells: list[Cell], todo: list[Cell]) -> None:
        """Before the first cell: all cells, and those still to make."""

    def started(self, cell: Cell, total: int) -> None:
        """A cell starts: ``total`` env steps (train cells) or episodes."""

    def advanced(self, cell: Cell, done: int, total: int) -> None:
        """``done`` of ``total`` steps or episodes of the current cell."""

    def finished(self, cell: Cell) -> None:
        """The cell is made."""

    def busy(self, cell: Cell, holder: str) -> None:
        """The cell's run is being trained by another process (pid ``holder``): left to it."""


@dataclass
class GridRun:
    """What :func:`run_grid` did."""

    cells: list[Cell]
    interrupted: Any = None
    """The TrainResult of the cell that was stopped (Ctrl-C, SIGTERM), else None."""
    busy: list[Cell] = field(default_factory=list)
    """Train cells another live process was training (their run folder's lock was held):
    left to it, so that two grids started on one folder share its cells."""


def run_grid(
    out: Path,
    envs: Sequence[str],
    agents: Sequence[str],
    seeds: int,
    *,
    total_steps: int,
    episodes: int,
    model: str | None = None,
    env_options: dict[str, Any] | None = None,
    progress: GridProgress | None = None,
    ppo_overrides: dict[str, Any] | None = None,
    vlm_options: dict[str, Any] | None = None,
    record: int = 0,
) -> GridRun:
    """Make every cell of the grid that is not done yet (:func:`plan`, :func:`run_cell`).

    Interrupt policy: a train cell stopped by Ctrl-C or SIGTERM has saved its last
    finished update; the grid stops there (returning that result in
    :attr:`GridRun.interrupted`) and the same call later continues from it.
    """
    if record < 0:
        raise VlmAgentError(f"--record must not be negative, not {record}")
    cells = plan(out, envs, agents, seeds)
    _check_models(cells, model, vlm_options)
    todo = [c for c in cells if c.state() != "done"]
    if progress is not None:
        progress.planned(cells, todo)
    busy: list[Cell] = []
    for cell in todo:
        holder = _holder(cell)
        if holder is not None:
            busy.append(cell)
            if progress is not None:
                progress.busy(cell, holder)
            continue
        unit = total_steps if cell.trains else episodes
        if progress is not None:
            progress.started(cell, unit)

        def on_update(m: dict[str, Any], cell: Cell = cell) -> None:
            if progress is not None:
                progress.advanced(cell, m["global_step"], m["total_steps"])

        def on_episode(done: int, ret: float, length: int, cell: Cell = cell) -> None:
            if progress is not None:
                progress.advanced(cell, done, episodes)

        try:
            result = run_cell(cell, total_steps=total_steps, episodes=episodes, model=model,
                              env_options=env_options, on_update=on_update,
                              on_episode=on_episode, ppo_overrides=ppo_overrides,
                              vlm_options=vlm_options, record=record)
        except RunInUse:  # another grid took the run between the look and the lock
            busy.append(cell)
            if progress is not None:
                progress.busy(cell, _holder(cell) or "another process")
            continue
        if getattr(result, "interrupted", False):
            return GridRun(cells, interrupted=result, busy=busy)
        if progress is not None:
            progress.finished(cell)
    return GridRun(cells, busy=busy)


def _made_with(cell: Cell) -> str | None:
    """The fingerprint of the model a VLM cell's runs were made with (its run's agent
    description, its results), as recorded; None where nothing records one (a new cell, a
    CNN or random one, or one made before fingerprints were recorded)."""
    import json

    files = ([RunDir(cell.path).config, cell.eval_path / RESULT] if cell.trains
             else [cell.path / RESULT])
    for f in files:
        if not f.is_file():
            continue
        data = json.loads(f.read_text())
        agent = data.get("agent")  # a run's config: the agent's description; a result: a name
        found = data.get("model_fingerprint") or (
            agent.get("model_fingerprint") if isinstance(agent, dict) else None)
        if found:
            return str(found)
    return None


def _check_models(cells: list[Cell], model: str | None,
                  vlm_options: dict[str, Any] | None) -> None:
    """A grid's VLM cells all come from the model it is run with: a cell made with another
    (the bundled model retrained, ``--model`` changed) is neither reused nor resumed."""
    from vlmagent.agents.config import DEFAULT_MODEL
    from vlmagent.models.loading import model_fingerprint

    vlm = [c for c in cells if c.kind == "vlm"]
    if not vlm:
        return
    now = model_fingerprint(model or (vlm_options or {}).get("model") or DEFAULT_MODEL)
    for cell in vlm:
        then = _made_with(cell)
        if then is not None and then != now:
            raise VlmAgentError(f"{cell.path} was made with another model ({then}; this grid's "
                                f"is {now}): move it away, or write this grid to another --out")


def _holder(cell: Cell) -> str | None:
    """The pid of another process training ``cell``'s run now, else None."""
    from vlmagent.ppo.runio import RunLock

    return RunLock(cell.path).holder() if cell.trains else None
