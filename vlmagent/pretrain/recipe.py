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


#: The bundled model's recipe after its first stage (the defaults of ``PretrainConfig``):
#: what :meth:`PretrainConfig.bundled` adds. v6's second stage teaches the generating
#: policy's answers, the comparison written first (``ahead_first``), with the answer's action
#: weighted as an action sample's (the action-share run ``a38``:
#: docs/results/action-share/run.sh); then the critic it ships, on the corpus with the grey
#: rooms (docs/results/critic-adapter/grey-room.sh) and v5's task mix, its adapters on all
#: four layers since v7 (docs/results/v7/: v6's two top layers read every env less well).
ANSWERS_STAGE: dict[str, Any] = {
    "samples": 30000, "steps": 1500, "lr": 1e-3, "warmup": 50, "seed": 7,
    "decision_weight": 1.0,
    "corpus_overrides": {
        "minigrid_reasoning": "ahead_first",
        "task_weights": {"action": 0.38, "generate": 0.47, "caption": 0.03, "spatial": 0.04,
                         "closer": 0.05, "compare": 0.0, "trap": 0.03},
    },
}
CRITIC_OPTIONS: dict[str, Any] = {
    "layers": 4,
    "corpus_overrides": {
        "task_weights": {"action": 0.6, "generate": 0.13, "caption": 0.06, "spatial": 0.08,
                         "closer": 0.09, "compare": 0.0, "trap": 0.04},
        "source_weights": {
            "frozenlake-4x4": 0.04, "frozenlake-5x5": 0.05, "frozenlake-6x6": 0.06,
            "frozenlake-7x7": 0.08, "frozenlake-9x9": 0.08, "frozenlake-10x10": 0.05,
            "vlmagent/GoToAmongGrey-v0": 0.30, "BabyAI-GoToLocal-v0": 0.15,
            "BabyAI-GoToLocalS8N7-v0": 0.05, "BabyAI-GoToLocalS6N4-v0": 0.03,
            "BabyAI-GoToObj-v0": 0.04, "BabyAI-GoToObjS4-v0": 0.02,
            "BabyAI-GoToObjS6-v1": 0.03, "MiniGrid-GoToObject-6x6-N2-v0": 0.02,
            "MiniGrid-GoToObject-8x8-N2-v0": 0.03, "MiniGrid-Empty-6x6-v0": 0.01,
            "MiniGrid-Empty-Random-6x6-v0": 0.01, "BabyAI-PickupDist-v0": 0.25,
            "BabyAI-PickupLoc-v0": 0.20},
    },
}
BUNDLED: dict[str, Any] = {"then": [ANSWERS_STAGE], "critic_steps": 3000,
                           "critic_options": CRITIC_OPTIONS}

#: Recipe fields newer than a record, at the value that was the recipe before they existed
#: (what the code did then): how an older ``pretrain.json`` (the bundled model's v5) reads.
PREDATES: dict[str, dict[str, Any]] = {
    "config": {"decision_weight": 0.0, "then": [], "critic_steps": 0, "critic_options": {}},
    "corpus": {"trap_conclusions": False, "minigrid_reasoning": "target_first"},
}

#: What a stage's match with a record leaves out: the recipe's later parts, and the corpus
#: overrides (their result, the corpus, is compared instead).
_NOT_STAGE = ("then", "critic_steps", "critic_options", "corpus_overrides")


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


def stage_option(text: str, config: type) -> dict[str, Any]:
    """One ``--then`` JSON object: fields of ``config`` (``PretrainConfig``, passed in: this
    module is what it imports), its corpus_overrides checked too."""
    change = json_object(text, "--then", config)
    if "corpus_overrides" in change:
        change["corpus_overrides"] = corpus_option(json.dumps(change["corpus_overrides"]),
                                                   "--then corpus_overrides")
    return change


def resumed_stages(record: dict[str, Any], cfg: Any, corpora: list[Any],
                   where: str) -> list[dict[str, Any]]:
    """The stage records of a ``pretrain.json`` (``where``'s) whose stages are this recipe's
    first ones, for a run that resumes from that folder instead of training them again.

    Each stage the record holds must be the recipe's stage of that number: the first its
    config (less the later stages and the critic) and its corpus, each later one its changes
    and corpus. Anything else is a one-line error naming the first field that differs.
    """
    from dataclasses import asdict

    done = 1 + len(record.get("stages", []))
    if done > 1 + len(cfg.then):
        raise VlmAgentError(f"--resume-from {where}: it holds {done} stages, this recipe has "
                            f"{1 + len(cfg.then)}")
    config = {**PREDATES["config"], **record["config"]}
    want = asdict(cfg)
    kept = [{"corpus": {**PREDATES["corpus"], **record["corpus"]},
             **{k: record[k] for k in ("corpus_seconds", "train_seconds", "history",
                                       "final_loss")}}]
    for key in sorted(set(want) | set(config)):
        if key not in _NOT_STAGE and config.get(key) != want.get(key):
            raise VlmAgentError(f"--resume-from {where}: its stage 1 has {key} "
                                f"{config.get(key)!r}, this recipe's {want.get(key)!r}")
    for i, stage in enumerate(record.get("stages", []), start=2):
        if stage["changes"] != cfg.then[i - 2]:
            raise VlmAgentError(f"--resume-from {where}: its stage {i} is not this recipe's")
        kept.append({k: v for k, v in stage.items() if k != "changes"})
    for i, (stage, corpus) in enumerate(zip(kept, corpora, strict=False), start=1):
        if stage["corpus"] != asdict(corpus):
            key = next(k for k in asdict(corpus) if stage["corpus"].get(k) != asdict(corpus)[k])
            raise VlmAgentError(f"--resume-from {where}: its stage {i}'s corpus has {key} "
                                f"{stage['corpus'].get(key)!r}, this recipe's "
                                f"{asdict(corpus)[key]!r}")
    return kept
