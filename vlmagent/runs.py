"""What `vlmagent train` and `vlmagent eval` do, as library calls (the CLI only prints).

Also used by `vlmagent compare`'s orchestration, so every run of the grid is made the
same way as a run started by hand.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import EpisodeStats
from vlmagent.provenance import provenance


def fresh_run_dir(root: Path, stem: str) -> Path:
    """``root/stem``, or ``root/stem-2``, ``-3``, ... : the first one that holds no run."""
    candidate, k = root / stem, 1
    while (candidate / "config.json").exists():
        k += 1
        candidate = root / f"{stem}-{k}"
    return candidate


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
    """The agent settings of a run: the preset's (:data:`AGENT_PRESETS`), then the user's."""
    from vlmagent.ppo.config import preset_agent_options

    return {**preset_agent_options(preset_name, agent_kind), **given}


def build_agent(
    agent_kind: str, env: str, env_options: dict[str, Any], options: dict[str, Any], seed: int
) -> Any:
    """Seed every RNG, then build the agent (so its initial weights follow the seed)."""
    from vlmagent.agents import make_agent
    from vlmagent.ppo.trainer import seed_everything

    seed_everything(seed)
    return make_agent(agent_kind, env=env, env_options=env_options, **options)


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
    """Train a new agent into ``out_dir``; returns the trainer's TrainResult. ``html``: the
    episode page of the closing held-out evaluation (:mod:`vlmagent.viewer`)."""
    from vlmagent.ppo.trainer import train

    agent = build_agent(agent_kind, env, env_options, agent_options, config.seed)
    return train(
        agent,
        env,
        config,
        out_dir,
        env_options=env_options,
        on_update=on_update,
        tensorboard=tensorboard,
        html=html,
    )


def continue_training(
    run_dir: Path,
    *,
    total_steps: int | None = None,
    on_update: Callable[[dict[str, Any]], None] | None = None,
    tensorboard: bool = False,
    html: Path | None = None,
) -> Any:
    """Resume ``run_dir`` exactly from its latest checkpoint (``html``: as
    :func:`start_training`)."""
    from vlmagent.ppo.trainer import resume

    if not Path(run_dir).exists():
        raise VlmAgentError(f"nothing to resume: {run_dir} does not exist")
    return resume(run_dir, total_steps=total_steps, on_update=on_update, tensorboard=tensorboard,
                  html=html)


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
        "seed": seed,
        "greedy": greedy,
        **extra,
        **stats.to_dict(),
        "provenance": provenance(),
    }


def agent_model(agent: Any) -> str | None:
    """The base model id/path of a VLM agent (None for others)."""
    desc = agent.describe()
    return desc.get("model") or (desc.get("config") or {}).get("model")


def load_for_eval(checkpoint: Path) -> tuple[Any, dict[str, Any]]:
    """(agent, checkpoint info) from a checkpoint dir, or a run dir (its ``final/`` or
    latest checkpoint)."""
    from vlmagent.checkpoint import latest_checkpoint, rebuild_agent

    path = Path(checkpoint)
    if not path.exists():
        raise VlmAgentError(f"checkpoint {path} does not exist")
    ckpt = latest_checkpoint(path)
    return rebuild_agent(ckpt), ckpt.info
