"""The token layout of one state's packed scoring row, from token-id lists alone (no torch,
no model): what :mod:`vlmagent.scoring` packs and :mod:`vlmagent.models.memory` counts.

A state's A action prompts share a token prefix (image + state prompt + assistant header +
action template); the packed row holds that prefix once, then each action's continuation.
(This module sits below :mod:`vlmagent.scoring` and does not import it: ``enc`` below is
its :class:`~vlmagent.scoring.EncodedStates`.)
"""

from __future__ import annotations

import os
from typing import Any

from vlmagent.errors import VlmAgentError


def shared_prefix_length(enc: Any, b: int) -> int:
    """Tokens of state ``b``'s shared prefix in the packed row: the actions' longest
    common token prefix, but never past the first action token (its logit comes from the
    last prefix token)."""
    # commonprefix compares any sequences element-wise (not only paths).
    lcp = min(len(os.path.commonprefix(enc.seqs[b])), min(enc.act_start[b]))
    if lcp <= enc.value_pos[b]:
        raise VlmAgentError("the action prompts of a state diverge inside the state prompt")
    return lcp
