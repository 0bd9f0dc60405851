"""What a run is called, and where and in which colour its label is drawn.

A label names an agent as the paper does (``VLM-PPO``, ``CNN-PPO``, ``VLM zero-shot``,
``Random``; ``VLM-PPO (eval)`` / ``CNN-PPO (eval)`` for evaluated checkpoints): each grid
agent's label is its record's (:data:`vlmagent.agents.lineup.GRID_AGENTS`). The loader
makes labels, the grouping sorts by them and the figure colours them, so how a run's
label is found, the legend order and the colours live here, once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from vlmagent.agents.lineup import grid_agent, recorded_policy

# Legend order and colours of the paper's four agents; any other label comes after them
# (alphabetically) and takes the next unused colour, so a label looks the same in every panel.
_KNOWN_LABELS = {
    "VLM-PPO": "tab:blue",
    "VLM zero-shot": "tab:orange",
    "CNN-PPO": "tab:green",
    "Random": "tab:gray",
    "VLM-PPO (eval)": "tab:purple",
    "CNN-PPO (eval)": "tab:olive",
}
_SPARE_COLOURS = ("tab:red", "tab:brown", "tab:pink", "tab:cyan", "black", "gold")


def train_label(agent: Any, policy: Any = None) -> str:
    """A train run's label from its config's ``agent`` (a dict, or just the kind): the
    label of its grid agent (:data:`~vlmagent.agents.lineup.GRID_AGENTS`), ``KIND-PPO``
    for a kind the grid does not train."""
    kind = agent.get("kind") if isinstance(agent, dict) else agent
    if not isinstance(kind, str) or not kind:
        return "unknown-PPO"
    if isinstance(agent, dict) and policy is None:
        policy = recorded_policy(agent)
    trained = grid_agent(kind, policy, trains=True)
    return trained.label if trained is not None else f"{kind.upper()}-PPO"


def result_label(result: dict[str, Any]) -> str:
    """A ``result.json``'s label: an evaluated checkpoint's is its train run's label plus
    `` (eval)``, any other result's (zero-shot, random) its untrained grid agent's label
    (``KIND zero-shot`` for a kind the grid has none of)."""
    agent = str(result.get("agent") or "unknown")
    policy = result.get("policy")
    kind = result.get("kind") or ("eval" if result.get("checkpoint") else "zeroshot")
    trained = grid_agent(agent, policy, trains=True)
    if kind == "eval" and trained is not None:
        return f"{trained.label} (eval)"
    untrained = grid_agent(agent, policy, trains=False)
    if untrained is not None:  # random: never trained, so also its "eval" results
        return untrained.label
    if kind == "eval":
        return f"{train_label(agent, policy)} (eval)"
    return f"{agent.upper()} zero-shot"


def label_order(label: str) -> tuple[int, str]:
    """Sort key: the paper's agents first, in legend order (a ``[model]`` suffix ignored),
    then every other label alphabetically."""
    base = label.split(" [", 1)[0]
    known = list(_KNOWN_LABELS)
    return (known.index(base) if base in known else len(known), label)


def label_colours(labels: Sequence[str]) -> dict[str, str]:
    """A fixed colour per label: the paper's agents keep theirs, others take spares in order."""
    colours: dict[str, str] = {}
    used = set()
    for label in sorted(set(labels), key=label_order):
        if label in _KNOWN_LABELS and _KNOWN_LABELS[label] not in used:
            colours[label] = _KNOWN_LABELS[label]
        else:
            spare = [c for c in _SPARE_COLOURS + tuple(_KNOWN_LABELS.values()) if c not in used]
            colours[label] = spare[0] if spare else "black"
        used.add(colours[label])
    return colours
