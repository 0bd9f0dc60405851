"""The answer of a generating policy: the format the model is asked to write, and how the
action is read back from what it wrote.

A generating policy (issue 23: the VLM writes its reasoning, then its action, as RL4VLM,
VAGEN, RAGEN and verl-agent train it) asks for::

    <think>a short reasoning</think><answer>move forward</answer>

and reads the action from the answer alone, by these rules (golden cases in
``tests/test_answers.py``):

1. There must be exactly one ``<answer>...</answer>`` pair; none (also an action named in
   the reasoning only, or an answer cut off before ``</answer>``) or several is invalid.
2. Its content, lower-cased with runs of whitespace made one space and the ends
   stripped, must equal one of the env's action names normalised the same way; anything
   else (two actions, an unknown one, punctuation, an empty answer) is invalid.

An invalid output is an *invalid step*: :func:`parse_answer` says why
(:data:`REASONS`), and the caller decides what the env does with it.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
ANSWER_OPEN, ANSWER_CLOSE = "<answer>", "</answer>"
#: The instruction after the state prompt; ``{actions}`` is the env's action names.
DEFAULT_INSTRUCTION = (
    "Think briefly inside <think></think>, then answer with exactly one of these actions "
    "inside <answer></answer>: {actions}."
)
#: Why an output is or is not a valid action.
REASONS = ("valid", "no answer", "several answers", "empty answer", "unknown action")

_ANSWER = re.compile(re.escape(ANSWER_OPEN) + r"(.*?)" + re.escape(ANSWER_CLOSE), re.DOTALL)


@dataclass(frozen=True)
class ParsedAnswer:
    """What :func:`parse_answer` read from one output."""

    action: int | None
    """The index of the action named (None: an invalid step)."""
    answer: str | None
    """The answer's content as written (None when there is no single answer)."""
    reason: str
    """One of :data:`REASONS`."""

    @property
    def valid(self) -> bool:
        return self.action is not None


def normalize(text: str) -> str:
    """Lower case, every run of whitespace one space, no space at the ends."""
    return " ".join(text.lower().split())


def instruction(action_names: Sequence[str], template: str = DEFAULT_INSTRUCTION) -> str:
    """The instruction that asks for the answer format, naming the env's actions."""
    if "{actions}" not in template:
        raise ValueError(f"the instruction template needs an {{actions}} field: {template!r}")
    return template.format(actions=", ".join(action_names))


def parse_answer(text: str, action_names: Sequence[str]) -> ParsedAnswer:
    """The action that ``text`` answers with, by the rules of the module docstring."""
    names = [normalize(n) for n in action_names]
    if len(set(names)) != len(names):
        raise ValueError(f"action names are not distinct once normalised: {list(action_names)}")
    answers = _ANSWER.findall(text)
    if not answers:
        return ParsedAnswer(None, None, "no answer")
    if len(answers) > 1:
        return ParsedAnswer(None, None, "several answers")
    answer = answers[0]
    said = normalize(answer)
    if not said:
        return ParsedAnswer(None, answer, "empty answer")
    if said not in names:
        return ParsedAnswer(None, answer, "unknown action")
    return ParsedAnswer(names.index(said), answer, "valid")
