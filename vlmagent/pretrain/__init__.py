"""Data for pretraining the bundled model: optimal-action oracles and a synthetic corpus.

:mod:`vlmagent.pretrain.oracle` labels states with optimal actions (FrozenLake, and
MiniGrid/BabyAI under the paper's macros); :mod:`vlmagent.pretrain.corpus` turns scenes of
NON-benchmark env variants into (image, prompt, answer) samples. Numpy only: no torch.
"""

from vlmagent.pretrain.corpus import (
    CorpusConfig,
    Sample,
    action_label_counts,
    forbidden_reason,
    generate_corpus,
    iter_corpus,
)

__all__ = [
    "CorpusConfig",
    "Sample",
    "action_label_counts",
    "forbidden_reason",
    "generate_corpus",
    "iter_corpus",
]
