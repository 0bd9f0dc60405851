"""Pretrain the bundled model ``vlmagent-tiny`` (seeded, CPU): from scratch, or on from ``--init``.

The bundled model is the defaults (the model card has the time and the results)::

    python scripts/pretrain_tiny.py --out vlmagent/assets/vlmagent-tiny --threads 1

``--init DIR`` continues from a model directory (its tokenizer and weights) instead, for a
further stage on another corpus seed or mix; ``--corpus JSON`` changes the mix (fields of
``CorpusConfig``: source and task weights, facing and text probabilities, ...).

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

from vlmagent.pretrain.train import PretrainConfig, pretrain


def corpus_overrides(text: str) -> dict:
    """``--corpus``'s JSON object, checked against CorpusConfig's fields (one-line exit)."""
    from vlmagent.pretrain.corpus import CorpusConfig

    try:
        given = json.loads(text)
    except json.JSONDecodeError as err:
        raise SystemExit(f"--corpus: not JSON ({err})") from None
    if not isinstance(given, dict):
        raise SystemExit("--corpus: a JSON object of CorpusConfig fields")
    known = {f.name for f in dataclasses.fields(CorpusConfig)}
    if unknown := sorted(set(given) - known):
        raise SystemExit(f"--corpus: unknown fields {unknown}; known: {sorted(known)}")
    return given


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="model directory to write")
    ap.add_argument("--quick", action="store_true", help="tiny corpus and model, a few steps")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--corpus", default=None, metavar="JSON",
                    help="fields of CorpusConfig to change, e.g. "
                         "'{\"task_weights\": {\"spatial\": 1.0}, \"text_prob\": 1.0}'")
    for f in dataclasses.fields(PretrainConfig):
        if f.name == "corpus_overrides":
            continue
        ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None)
    args = ap.parse_args()
    cfg = PretrainConfig()
    if args.quick:
        cfg = dataclasses.replace(cfg, samples=200, steps=4, batch_size=8, hidden=64, layers=1,
                                  intermediate=128, vocab_size=600, log_every=2)
    overrides = {f.name: getattr(args, f.name) for f in dataclasses.fields(PretrainConfig)
                 if f.name != "corpus_overrides" and getattr(args, f.name, None) is not None}
    if args.corpus is not None:
        overrides["corpus_overrides"] = corpus_overrides(args.corpus)
    cfg = dataclasses.replace(cfg, **overrides)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    summary = pretrain(cfg, args.out, log=lambda s: print(s, flush=True))
    print(json.dumps({k: v for k, v in summary.items() if k != "history"}))


if __name__ == "__main__":
    main()
