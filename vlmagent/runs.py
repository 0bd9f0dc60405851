"""What the commands do, as library calls (the CLI only parses and prints).

Train and resume (with the closing reports: the held-out comparison and the episode
page), evaluate into a result file, and where runs go by default. Also used
by `vlmagent compare`'s grid (:mod:`vlmagent.grid`), so every run of the grid is made
the same way as a run started by hand.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmagent.agents import build_agent
from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import EpisodeStats
from vlmagent.models.loading import model_fingerprint
from vlmagent.provenance import provenance
from vlmagent.rundir import RESULT, RunDir, fresh_run_dir

#: Where runs go when no ``--out`` is given.
RUNS_ROOT = Path("runs")
#: Episodes of the closing held-out evaluation that ``train --html`` shows step by step.
HTML_EPISODES = 5


def run_name(kind: str, policy: str | None) -> str:
    """The agent's part of a default run folder's name: its grid agent's
    (:data:`~vlmagent.agents.lineup.GRID_AGENTS`; ``vlm-gen`` for the generating VLM
    policy, so its runs and results never share the scoring one's), else the kind."""
    from vlmagent.agents.lineup import grid_agent

    record = grid_agent(kind, policy)
    return record.run_name if record is not None else kind


def agent_policy(agent: Any) -> str | None:
    """A VLM agent's policy (``score`` or ``generate``); None for the other agents."""
    from vlmagent.agents.lineup import recorded_policy

    return recorded_policy(agent.describe())


def default_run_dir(
    command: str, env: str | None = None, agent: str | None = None, seed: int | None = None
) -> Path:
    """``runs/COMMAND/ENV-AGENT-seedS`` (the parts given; ``runs/COMMAND`` with none).

    A train run never reuses a folder that holds one: ``-2``, ``-3``, ... are appended
    (:func:`fresh_run_dir`); the results of other commands are overwritten.
    """
    parts = [env.replace("/", "_")] if env else []
    parts += [agent] if agent else []
    parts += [f"seed{seed}"] if seed is not None else []
    root = RUNS_ROOT / command
    if not parts:
        return root
    stem = "-".join(parts)
    return fresh_run_dir(root, stem) if command == "train" else root / stem


def ppo_config(agent_kind: str, preset_name: str, overrides: dict[str, Any]) -> Any:
    """The preset for ``agent_kind`` with the options the user set (None = keep)."""
    from vlmagent.ppo.config import preset

    base = preset(preset_name, agent_kind)
    given = {k: v for k, v in overrides.items() if v is not None}
    unknown = set(given) - {f.name for f in dataclasses.fields(base)}
    if unknown:
        raise VlmAgentError(f"unknown PPO settings: {', '.join(sorted(unknown))}")
    return dataclasses.replace(base, **given)


def agent_options(agent_kind: str, preset_name: str, given: dict[str, Any]) -> dict[str, Any]:
    """The agent settings of a run: the preset's (:data:`AGENT_PRESETS`), then the user's.
    A preset's settings of the scoring policy alone (:data:`SCORING_ONLY`, the policy head)
    are left out for a generating policy."""
    from vlmagent.agents.config import SCORING_ONLY
    from vlmagent.ppo.config import preset_agent_options

    preset = preset_agent_options(preset_name, agent_kind)
    if given.get("policy") == "generate":
        preset = {k: v for k, v in preset.items() if k not in SCORING_ONLY}
    return {**preset, **given}


def cnn_dry_run_report(
    env: str, env_options: dict[str, Any], options: dict[str, Any], seed: int
) -> dict[str, Any]:
    """The CNN agent's parameter counts and fp32 weight bytes (the VLM's ``--dry-run``
    report has the same keys; see :func:`vlmagent.agents.dry_run.dry_run_report`)."""
    policy = build_agent("cnn", env, env_options, options, seed)
    n = sum(p.numel() for p in policy.parameters())
    return {
        "family": "cnn",
        "total_params": n,
        "trainable_params": n,
        "lora_params": 0,
        "value_head_params": sum(p.numel() for p in policy.critic.parameters()),
        "weight_bytes": 4 * n,
    }


def start_training(
    agent_kind: str,
    env: str,
    config: Any,
    out_dir: Path,
    *,
    env_options: dict[str, Any],
    agent_options: dict[str, Any],
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    html: Path | None = None,
) -> Any:
    """Train a new agent into ``out_dir``, then write its closing reports
    (:func:`closing_reports`, still under the run folder's lock); returns the trainer's
    TrainResult."""
    from vlmagent.ppo.trainer import train

    check_closing_reports(config, html)
    agent = build_agent(agent_kind, env, env_options, agent_options, config.seed)
    return train(agent, env, config, out_dir, env_options=env_options, on_update=on_update,
                 tensorboard=tensorboard, on_finish=lambda r: closing_reports(r, html))


def continue_training(
    run_dir: Path,
    *,
    total_steps: int | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    html: Path | None = None,
) -> Any:
    """Resume ``run_dir`` exactly from its latest checkpoint, then write the closing
    reports as :func:`start_training` does."""
    from vlmagent.ppo.trainer import read_run_config, resume

    if not Path(run_dir).exists():
        raise VlmAgentError(f"nothing to resume: {run_dir} does not exist")
    if html is not None:
        check_closing_reports(read_run_config(RunDir.of(run_dir))[1], html)
    return resume(run_dir, total_steps=total_steps, on_update=on_update,
                  tensorboard=tensorboard, on_finish=lambda r: closing_reports(r, html))


def check_closing_reports(config: Any, html: Path | None) -> None:
    """Refuse, before training, an episode page that cannot be written (``config``: the
    run's PPO settings)."""
    if html is None:
        return
    from vlmagent.viewer import check_html_path

    check_html_path(html)
    if config.final_eval_episodes < 1:
        raise VlmAgentError("--html shows the closing held-out evaluation: it needs "
                            "--final-eval-episodes of at least 1")


def closing_reports(result: Any, html: Path | None = None) -> Any:
    """After a completed run (main process): the final policy against the starting one on
    ``final_eval_episodes`` held-out episodes, the same for both (``heldout.json``), and
    with ``html`` the final policy's first :data:`HTML_EPISODES` of them as an episode page
    (:mod:`vlmagent.viewer`; checked before training by :func:`check_closing_reports`).
    Returns ``result`` with both."""
    config = result.config
    if result.interrupted or not result.is_main or config is None:
        return result
    if config.final_eval_episodes < 1:
        return result
    from vlmagent.fileio import json_safe, write_json_atomic
    from vlmagent.heldout import final_vs_start

    agent, env = result.agent, result.env_name
    held = final_vs_start(agent, env, episodes=config.final_eval_episodes,
                          seed=config.eval_seed, greedy=config.eval_greedy,
                          env_options=result.env_options, record=HTML_EPISODES if html else 0)
    agent.train()
    if html is not None:
        from vlmagent.viewer import write_episode_report

        write_episode_report(html, held.final.records, agent,
                             title=f"{env}: {agent.kind} after {config.total_steps} steps",
                             meta={"run": str(result.out_dir), "env": env, "agent": agent.kind,
                                   "eval seed": config.eval_seed, "greedy": config.eval_greedy,
                                   "held-out result": held.line})
    row = json_safe({"eval_seed": config.eval_seed, "greedy": config.eval_greedy,
                     **held.to_dict()})
    write_json_atomic(RunDir(result.out_dir).heldout, row)
    return dataclasses.replace(result, heldout=row, html=html)


def result_row(
    kind: str,
    env: str,
    agent: str,
    model: str | None,
    seed: int,
    greedy: bool,
    stats: EpisodeStats,
    **extra: Any,
) -> dict[str, Any]:
    """The JSON object zeroshot and eval print and write as ``result.json``."""
    return {
        "kind": kind,
        "env": env,
        "agent": agent,
        "model": model,
        "model_fingerprint": model_fingerprint(model),
        "seed": seed,
        "greedy": greedy,
        **extra,
        **stats.to_dict(),
        "provenance": provenance(),
    }


@dataclass
class Evaluation:
    """What :func:`evaluate_to_result` did."""

    row: dict[str, Any]
    """The result row, as written to ``result_path``."""
    stats: EpisodeStats
    result_path: Path
    html_bytes: int | None = None
    """Size of the episode page, when one was written."""


def evaluate_to_result(
    agent: Any,
    env: str,
    out_dir: Path,
    *,
    kind: str,
    episodes: int,
    seed: int,
    greedy: bool = False,
    env_options: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    on_episode: Callable[[int, float, int], None] | None = None,
    gif: Path | None = None,
    html: Path | None = None,
    html_title: str = "",
    html_episodes: int | None = None,
) -> Evaluation:
    """Evaluate ``agent`` on ``episodes`` fixed episodes, build the result row
    (:func:`result_row`, ``kind`` = ``zeroshot`` or ``eval``, plus ``extra``) and write it
    to the result file of ``out_dir``.

    ``gif``: also an animated GIF of one episode; ``html``: also the episode viewer's page
    (:mod:`vlmagent.viewer`) of the first ``html_episodes`` episodes (None: every one); both
    paths are recorded in the row.
    """
    from vlmagent.evaluate import evaluate
    from vlmagent.fileio import write_json_atomic

    env_opts = dict(env_options or {})
    stats = evaluate(agent, env, episodes=episodes, seed=seed, greedy=greedy,
                     env_options=env_opts, on_episode=on_episode,
                     record=0 if html is None else min(episodes, html_episodes or episodes))
    policy = agent_policy(agent)
    row = result_row(kind, env, agent.kind, agent_model(agent), seed, greedy, stats,
                     **({} if policy is None else {"policy": policy}), **(extra or {}))
    if gif is not None:
        from vlmagent.gif import record_gif

        record_gif(agent, env, gif, seed=seed, greedy=greedy, env_options=env_opts)
        row["gif"] = str(gif)
    size = None
    if html is not None:
        from vlmagent.viewer import result_meta, write_episode_report

        size = write_episode_report(html, stats.records, agent, title=html_title,
                                    meta=result_meta(row))
        row["html"] = str(html)
    path = Path(out_dir) / RESULT
    write_json_atomic(path, row)
    return Evaluation(row, stats, path, size)


def agent_model(agent: Any) -> str | None:
    """The base model id/path of a VLM agent (None for others)."""
    desc = agent.describe()
    return desc.get("model") or (desc.get("config") or {}).get("model")


def load_for_eval(checkpoint: Path) -> tuple[Any, dict[str, Any]]:
    """(agent, checkpoint info) from a checkpoint dir, or a run dir (its ``final/`` or
    latest checkpoint)."""
    from vlmagent.checkpoint import rebuild_agent
    from vlmagent.rundir import latest_checkpoint

    path = Path(checkpoint)
    if not path.exists():
        raise VlmAgentError(f"checkpoint {path} does not exist")
    ckpt = latest_checkpoint(path)
    return rebuild_agent(ckpt), ckpt.info
