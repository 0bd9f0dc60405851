"""Pretrain the bundled model ``vlmagent-tiny`` (seeded, CPU): from scratch, or on from ``--init``.

The bundled model is the defaults (the model card has the time and the results): from
scratch, ``PretrainConfig.bundled()``, its first stage, its later stage and its critic::

    python scripts/pretrain_tiny.py --out vlmagent/assets/vlmagent-tiny --threads 1

``--init DIR`` continues from a model directory (its tokenizer and weights) instead, for
one further stage on another corpus seed or mix (the bundled recipe's later stage and
critic are then left out: ``--then`` and ``--critic-steps`` add such); ``--corpus JSON``
changes the mix (fields of ``CorpusConfig``: source and task weights, facing and text
probabilities, ...); ``--then JSON`` (repeatable) adds a further stage in the same
command, a JSON object of the ``PretrainConfig`` fields it changes
(``vlmagent.pretrain.recipe.STAGE_FIELDS``), e.g.
``'{"steps": 1500, "lr": 1e-3, "corpus_overrides": {"text_prob": 1.0}}'``. ``--resume-from
DIR`` takes the first stages from a folder that this recipe's run (or an earlier recipe
with the same first stages) wrote, and trains only the rest: the same weights.

Generates the synthetic corpus from NON-benchmark gridworld scenes
(:mod:`vlmagent.pretrain.corpus`), trains a byte-level BPE tokenizer and an Idefics v1
model on it (:mod:`vlmagent.pretrain.train`), and writes a Hugging Face model directory
that loads through ``--model DIR``. ``--quick`` is the seconds-long setting CI runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from vlmagent.errors import VlmAgentError
from vlmagent.pretrain import recipe
from vlmagent.pretrain.train import PretrainConfig, pretrain

#: PretrainConfig's fields given as JSON (their own options), not as plain values.
DICT_FIELDS = ("corpus_overrides", "then", "critic_options")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="model directory to write")
    ap.add_argument("--quick", action="store_true", help="tiny corpus and model, a few steps")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--corpus", default=None, metavar="JSON",
                    help="fields of CorpusConfig to change, e.g. "
                         "'{\"task_weights\": {\"spatial\": 1.0}, \"text_prob\": 1.0}'")
    ap.add_argument("--then", action="append", default=[], metavar="JSON",
                    help="a further stage: the PretrainConfig fields it changes (repeatable)")
    ap.add_argument("--resume-from", type=Path, default=None, metavar="DIR",
                    help="a model folder this recipe's first stages wrote: train the rest")
    ap.add_argument("--critic-options", default=None, metavar="JSON",
                    help="with --critic-steps: fields of CriticConfig, e.g. '{\"lr\": 3e-4}'")
    for f in dataclasses.fields(PretrainConfig):
        if f.name in DICT_FIELDS:
            continue
        ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None)
    args = ap.parse_args()
    cfg = PretrainConfig.bundled()
    if args.quick or args.init is not None:  # one stage, unless --then adds more
        cfg = dataclasses.replace(cfg, then=[], critic_steps=0, critic_options={})
    if args.quick:
        cfg = dataclasses.replace(cfg, samples=200, steps=4, batch_size=8, hidden=64, layers=1,
                                  intermediate=128, vocab_size=600, log_every=2)
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(PretrainConfig)
                 if f.name not in DICT_FIELDS and getattr(args, f.name, None) is not None}
    try:  # a bad option, stage or critic fails now, not after the first stage's hour
        if args.critic_options is not None:
            overrides["critic_options"] = recipe.critic_option(args.critic_options)
        if args.corpus is not None:
            overrides["corpus_overrides"] = recipe.corpus_option(args.corpus)
        if args.then:
            overrides["then"] = [recipe.stage_option(text, PretrainConfig) for text in args.then]
        cfg = dataclasses.replace(cfg, **overrides)
        recipe.stage_configs(cfg)
        recipe.critic_config(cfg)
    except VlmAgentError as err:
        raise SystemExit(str(err)) from None
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    try:
        summary = pretrain(cfg, args.out, log=lambda s: print(s, flush=True),
                           resume_from=args.resume_from)
    except VlmAgentError as err:
        raise SystemExit(str(err)) from None
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}))


if __name__ == "__main__":
    main()
