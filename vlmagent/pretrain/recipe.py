"""A pretraining recipe's parts: its stages (``PretrainConfig.then``), its critic, and what a
``pretrain.json`` says was trained last. Light (no torch): the script checks a recipe
before its first hour of training."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

from vlmagent.errors import VlmAgentError

#: The fields a later stage (:attr:`PretrainConfig.then`) may change: the model's size and
#: tokenizer are the first stage's.
STAGE_FIELDS = ("samples", "steps", "batch_size", "lr", "warmup", "weight_decay", "grad_clip",
                "seed", "render_size", "log_every", "value_coef", "decision_weight",
                "corpus_overrides")


def stage_configs(cfg: Any) -> list[Any]:
    """The config of each stage of ``cfg``: itself (without ``then``), then each of
    ``then``'s changes applied to the stage before. A bad stage is a one-line error."""
    from dataclasses import replace

    stages = [replace(cfg, then=[])]
    for i, change in enumerate(cfg.then, start=2):
        if not isinstance(change, dict):
            raise VlmAgentError(f"stage {i}: a JSON object of PretrainConfig fields")
        if bad := sorted(set(change) - set(STAGE_FIELDS)):
            raise VlmAgentError(f"stage {i}: {bad} cannot change after the first stage; a "
                                f"later stage may change {list(STAGE_FIELDS)}")
        before = stages[-1]
        corpus = {**before.corpus_overrides, **change.get("corpus_overrides", {})}
        stages.append(replace(before, **{**change, "corpus_overrides": corpus}))
    for i, s in enumerate(stages, start=1):
        if s.steps < 1 or s.batch_size < 1 or s.samples < s.batch_size:
            where = f"stage {i}: " if len(stages) > 1 else ""
            raise VlmAgentError(f"{where}pretraining needs steps >= 1 and samples >= batch "
                                "size >= 1")
    return stages


def critic_config(cfg: Any) -> Any:
    """The shipped critic's :class:`~vlmagent.pretrain.critic.CriticConfig` (seeded from
    the model's seed unless told), or None with ``critic_steps`` 0."""
    if cfg.critic_steps < 0:
        raise VlmAgentError(f"critic_steps must not be negative, not {cfg.critic_steps}")
    if cfg.critic_steps == 0:
        return None
    from vlmagent.pretrain.critic import CriticConfig

    known = set(CriticConfig.__dataclass_fields__) - {"steps"}
    if bad := sorted(set(cfg.critic_options) - known):
        raise VlmAgentError(f"critic_options: unknown fields {bad}; known: {sorted(known)}")
    from vlmagent.pretrain.corpus import CorpusConfig

    corpus = dict(cfg.critic_options.get("corpus_overrides") or {})
    if bad := sorted(set(corpus) - set(CorpusConfig.__dataclass_fields__)):
        raise VlmAgentError(f"critic_options corpus_overrides: unknown fields {bad}")
    return CriticConfig(**{"seed": cfg.seed, **cfg.critic_options, "steps": cfg.critic_steps})


def trained_corpus(record: dict[str, Any]) -> dict[str, Any]:
    """The corpus settings of a ``pretrain.json`` record's last stage (what the model saw
    last: its reasoning style, say)."""
    return record["stages"][-1]["corpus"] if record.get("stages") else record["corpus"]


def json_object(text: str, option: str, of: type) -> dict[str, Any]:
    """``option``'s JSON object (a command-line value), checked against the fields of the
    dataclass ``of``: a one-line error for bad JSON, a non-object or an unknown field."""
    try:
        given = json.loads(text)
    except json.JSONDecodeError as err:
        raise VlmAgentError(f"{option}: not JSON ({err})") from None
    if not isinstance(given, dict):
        raise VlmAgentError(f"{option}: a JSON object of {of.__name__} fields")
    known = {f.name for f in dataclasses.fields(of)}
    if unknown := sorted(set(given) - known):
        raise VlmAgentError(f"{option}: unknown fields {unknown}; known: {sorted(known)}")
    return given


def corpus_option(text: str, option: str = "--corpus") -> dict[str, Any]:
    """A ``--corpus`` JSON object: fields of CorpusConfig."""
    from vlmagent.pretrain.corpus_config import CorpusConfig

    return json_object(text, option, CorpusConfig)


def critic_option(text: str) -> dict[str, Any]:
    """A ``--critic-options`` JSON object: fields of CriticConfig."""
    from vlmagent.pretrain.critic import CriticConfig

    return json_object(text, "--critic-options", CriticConfig)


def stage_option(text: str) -> dict[str, Any]:
    """One ``--then`` JSON object: PretrainConfig fields, its corpus_overrides checked too."""
    from vlmagent.pretrain.train import PretrainConfig

    change = json_object(text, "--then", PretrainConfig)
    if "corpus_overrides" in change:
        change["corpus_overrides"] = corpus_option(json.dumps(change["corpus_overrides"]),
                                                   "--then corpus_overrides")
    return change
