"""Did training help? The final policy against the starting policy on held-out episodes.

``vlmagent train`` ends with this comparison (``final policy 0.41 vs zero-shot 0.29 on 20
held-out episodes (+0.12)``), and ``bench/learning.py`` uses it for its paired t.

The starting policy comes from :meth:`Agent.starting_policy`: for the VLM agent the
adapters disabled, which is exactly the zero-shot policy (LoRA starts at ``B = 0``). Its
evaluation only depends on the model weights, the prompt and scoring settings, the env
and the episodes, so it is cached on disk per (model, settings, env, episodes, seed) under
``$VLMAGENT_CACHE_DIR`` (default ``~/.cache/vlmagent``) and not recomputed. Agents with no
starting policy to return to (the CNN) are compared with the random agent instead.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vlmagent.evaluate import EpisodeStats, evaluate
from vlmagent.models.loading import model_fingerprint
from vlmagent.stats import PairedDiff, format_diff, paired_diff

#: Settings of a VLM agent that do not change its starting policy (LoRA starts at zero).
_NOT_IN_START = ("lora_r", "lora_alpha", "lora_dropout", "lora_targets", "lora_layers",
                 "value_input", "detach_value", "device", "reasoning_weight", "policy_head",
                 "prior_cutoff", "pretrained_value_head", "critic")


def cache_dir() -> Path:
    """Where cached baseline evaluations live."""
    root = os.environ.get("VLMAGENT_CACHE_DIR")
    return Path(root) if root else Path.home() / ".cache" / "vlmagent"


def baseline_key(agent: Any, env: str, env_options: dict[str, Any], episodes: int, seed: int,
                 greedy: bool) -> str:
    """The cache key of ``agent``'s starting-policy evaluation."""
    desc = agent.describe()
    cfg = {k: v for k, v in (desc.get("config") or {}).items() if k not in _NOT_IN_START}
    ident = {
        "kind": desc.get("kind"),
        "model": model_fingerprint(str(desc.get("model") or cfg.get("model"))),
        "config": cfg,
        "resolved": desc.get("resolved"),
        "action_names": desc.get("action_names"),
        "env": env,
        "env_options": env_options,
        "episodes": int(episodes),
        "seed": int(seed),
        "greedy": bool(greedy),
    }
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


@dataclass(frozen=True)
class HeldOut:
    """The final policy and its baseline on the same held-out episodes."""

    final: EpisodeStats
    baseline: EpisodeStats
    baseline_label: str
    """``zero-shot`` (the starting policy) or ``random``."""
    diff: PairedDiff
    cached: bool
    """Whether the baseline came from the cache."""

    @property
    def line(self) -> str:
        return (
            f"final policy {self.final.mean_return:.2f} vs {self.baseline_label} "
            f"{self.baseline.mean_return:.2f} on {self.final.episodes} held-out episodes "
            f"({self.diff.mean_diff:+.2f})"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "baseline": self.baseline_label,
            "final": self.final.to_dict(),
            "start": self.baseline.to_dict(),
            "diff": self.diff.to_dict(),
            "summary": self.line,
            "detail": format_diff(self.diff),
        }


def starting_policy_stats(agent: Any, env: str, *, episodes: int, seed: int = 0,
                          greedy: bool = False, env_options: dict[str, Any] | None = None,
                          use_cache: bool = True) -> tuple[EpisodeStats, str, bool]:
    """(stats, label, cached) of the policy ``agent`` started from on the held-out episodes."""
    env_options = dict(env_options or {})
    ctx = agent.starting_policy()
    if ctx is None:
        from vlmagent.agents.random import RandomAgent

        stats = evaluate(RandomAgent(agent.action_names), env, episodes=episodes, seed=seed,
                         greedy=greedy, env_options=env_options)
        return stats, "random", False
    path = cache_dir() / "baselines" / (
        baseline_key(agent, env, env_options, episodes, seed, greedy) + ".json")
    if use_cache and path.is_file():
        try:
            return EpisodeStats.from_dict(json.loads(path.read_text())), "zero-shot", True
        except (json.JSONDecodeError, KeyError, TypeError):
            pass  # a damaged cache entry is recomputed
    with ctx:
        stats = evaluate(agent, env, episodes=episodes, seed=seed, greedy=greedy,
                         env_options=env_options)
    if use_cache:
        from vlmagent.fileio import write_json_atomic

        try:
            write_json_atomic(path, stats.to_dict())
        except OSError:
            pass  # a read-only cache only costs time
    return stats, "zero-shot", False


def final_vs_start(agent: Any, env: str, *, episodes: int, seed: int = 0, greedy: bool = False,
                   env_options: dict[str, Any] | None = None, use_cache: bool = True,
                   record: int = 0) -> HeldOut:
    """Evaluate ``agent`` and its starting policy on the same held-out episodes; the final
    policy's first ``record`` episodes are kept step by step (``final.records``)."""
    final = evaluate(agent, env, episodes=episodes, seed=seed, greedy=greedy,
                     env_options=env_options, record=record)
    base, label, cached = starting_policy_stats(
        agent, env, episodes=episodes, seed=seed, greedy=greedy, env_options=env_options,
        use_cache=use_cache)
    return HeldOut(final, base, label, paired_diff(final.returns, base.returns), cached)
