"""Train the critic a model ships with (``MODEL/critic/``), on the model as it is.

``scripts/pretrain_tiny.py --critic-steps N`` trains it as the last step of pretraining;
this trains (or retrains) it for a model folder that exists, e.g. the bundled one copied::

    python scripts/pretrain_critic.py --model DIR --steps 3000

The corpus is the one the model was pretrained with last (its ``pretrain.json``; the
defaults without one), ``--corpus JSON`` changing fields of it; the record is written to
``DIR/critic/critic.json``. See :mod:`vlmagent.pretrain.critic`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from vlmagent.errors import VlmAgentError
from vlmagent.pretrain.critic import CriticConfig, pretrain_critic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="model directory (written to)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--corpus", default=None, metavar="JSON",
                    help="fields of CorpusConfig to change from the model's last corpus")
    for f in dataclasses.fields(CriticConfig):
        if f.name != "corpus_overrides":  # that is --corpus
            ap.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=None)
    args = ap.parse_args()
    from vlmagent.pretrain.corpus import CorpusConfig
    from vlmagent.pretrain.recipe import corpus_option, trained_corpus

    cfg = CriticConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(CriticConfig)
                          if getattr(args, f.name, None) is not None})
    record_path = args.model / "pretrain.json"
    corpus = trained_corpus(json.loads(record_path.read_text())) if record_path.is_file() else {}
    try:
        if args.corpus is not None:
            cfg.corpus_overrides = corpus_option(args.corpus)
        corpus_cfg = CorpusConfig(**corpus)
        if not (args.model / "config.json").is_file():
            raise VlmAgentError(f"--model {args.model}: not a model directory (no config.json)")
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        record = pretrain_critic(args.model, cfg, corpus_cfg, log=lambda s: print(s, flush=True))
    except VlmAgentError as err:
        raise SystemExit(str(err)) from None
    from vlmagent.provenance import provenance

    record["provenance"] = provenance()
    (args.model / "critic" / "critic.json").write_text(json.dumps(record, indent=1) + "\n")
    print(json.dumps({k: v for k, v in record.items() if k not in ("history", "corpus")}))


if __name__ == "__main__":
    main()
