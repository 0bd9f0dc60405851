"""Action log-likelihoods (Eq. 1) for a batch of states, fast and exact.

    log P(a_i | P, Q) = sum_j log P(w_j^i | P, Q, w_<j^i)

Only the action's OWN tokens count (those overlapping the action text), summed
(``action_norm="sum"``) or divided by the action's token or word count.

Two paths with the same result (tests assert it to 1e-5 in fp32):

- ``"prefix"`` (default): the A prompts of a state share a token prefix; each state is
  ONE packed row (the prefix once, then the A continuations), scored in a single forward
  with a 4D tree-attention mask. Nothing is run or stored per action.
- ``"full"`` (reference): one forward per (state, action) prompt, as the paper's code.

One module per job, composed by :class:`ActionScorer` (:mod:`~vlmagent.scoring.scorer`);
each module's docstring says how it departs from the textbook:

- :mod:`~vlmagent.scoring.encoding`: prompts and images into token ids and image inputs
  (:class:`EncodedStates`), the action tokens' and the value token's positions, the
  processor's image expansion spliced onto our tokenization;
- :mod:`~vlmagent.scoring.packing`: a state's packed row, its positions (M-RoPE too) and
  its tree-attention mask (Gemma 3's bidirectional image and sliding-window masks too);
- :mod:`~vlmagent.scoring.forward`: the decoder's forward of one prompt or of packed
  rows, with the frozen lower layers' output kept per state (:class:`LowerState`);
- :mod:`~vlmagent.scoring.likelihood`: the LM head on the scored rows only, in fp32 or
  wider, the sums per action, ``action_norm``, and the value head's input;
- :mod:`~vlmagent.scoring.model`: the model's parts these read (head, dtype, device).

The token layout of a packed row that the memory estimate also counts is in
:mod:`vlmagent.models.rows` (below this package).
"""

from __future__ import annotations

from vlmagent.models.rows import shared_prefix_length
from vlmagent.scoring.encoding import EncodedStates, LowerState, PromptEncoder, merge_encoded
from vlmagent.scoring.forward import ScoringForward
from vlmagent.scoring.likelihood import (
    ACTION_NORMS,
    LOGIT_CHUNK_BYTES,
    VALUE_INPUTS,
    ScoreOutput,
    _WideLinear,
    head_logits,
    value_input_size,
)
from vlmagent.scoring.packing import PackedRows, RowPacker
from vlmagent.scoring.scorer import SCORING_MODES, ActionScorer

__all__ = [
    "ACTION_NORMS",
    "LOGIT_CHUNK_BYTES",
    "SCORING_MODES",
    "VALUE_INPUTS",
    "ActionScorer",
    "EncodedStates",
    "LowerState",
    "PackedRows",
    "PromptEncoder",
    "RowPacker",
    "ScoreOutput",
    "ScoringForward",
    "_WideLinear",
    "head_logits",
    "merge_encoded",
    "shared_prefix_length",
    "value_input_size",
]
