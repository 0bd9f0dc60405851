"""The corpus's text helpers shared by both worlds: reading a description's ``I see:``
lines, and building the prompts and answers whose wording does not depend on the world.

Answers are read off the rule-based description (:mod:`vlmagent.envs.describe`) rather
than off the env's state, so a corpus answer can never disagree with the text beside it;
the ``action`` and ``generate`` texts are the agent's own templates
(:mod:`vlmagent.prompts`, :mod:`vlmagent.answers`), so pretraining sees exactly what PPO
will. Pure string functions (and the corpus RNG where a wording is drawn).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

import numpy as np

from vlmagent.answers import ANSWER_CLOSE, ANSWER_OPEN, THINK_CLOSE, THINK_OPEN, instruction
from vlmagent.prompts import DEFAULT_ACTION_TEMPLATE, DEFAULT_STATE_TEMPLATE

CAPTION_PROMPTS = ("Describe what you see.", "What do you see?", "Describe the scene.")

_SEE_LINE = re.compile(r"^- (?P<thing>[^\d]+?) (?P<where>\d+ steps? .+|right under me)$")


def seen_things(description: str) -> list[tuple[str, str]]:
    """(thing, where) of each ``- <thing> <where>`` line: ("a red key", "1 step ahead of me")."""
    out = []
    for line in description.splitlines():
        m = _SEE_LINE.match(line)
        if m:
            out.append((m.group("thing"), m.group("where")))
    return out


def definite(thing: str) -> str:
    """``a red key`` -> ``the red key`` (``the goal``, ``lava`` unchanged)."""
    for art in ("a ", "an "):
        if thing.startswith(art):
            return "the " + thing[len(art) :]
    return thing


def cap(text: str) -> str:
    """``text`` with its first letter upper case (the start of an answer sentence)."""
    return text[:1].upper() + text[1:]


def visible_part(description: str) -> str:
    """The description minus what the image cannot show (last action, actions, mission)."""
    drop = ("I took action ", "Possible game actions are: ", "My mission is: ")
    return "\n".join(line for line in description.splitlines() if not line.startswith(drop))


def caption_qa(description: str, rng: np.random.Generator) -> tuple[str, str]:
    """A ``caption`` sample's (prompt, answer): one of :data:`CAPTION_PROMPTS` and the
    visible part of the description."""
    return CAPTION_PROMPTS[int(rng.integers(len(CAPTION_PROMPTS)))], visible_part(description)


def action_answer(action: str) -> str:
    """The assistant text of an ``action`` sample."""
    return DEFAULT_ACTION_TEMPLATE.format(action)


def parse_action_answer(answer: str) -> str | None:
    """The action inside an ``action`` answer, or None if it is not one."""
    before, after = DEFAULT_ACTION_TEMPLATE.split("{}")
    if answer.startswith(before) and answer.endswith(after):
        return answer[len(before) : len(answer) - len(after)]
    return None


def generation_prompt(description: str, actions: Iterable[str]) -> str:
    """The user text of a ``generate`` sample: what the generating policy's prompt holds
    (:meth:`vlmagent.prompts.PromptBuilder.generation_prompt`, default templates)."""
    return f"{DEFAULT_STATE_TEMPLATE.format(description)} {instruction(list(actions))}"


def generation_answer(reasoning: str, action: str) -> str:
    """``<think>reasoning</think><answer>action</answer>``."""
    return f"{THINK_OPEN}{reasoning}{THINK_CLOSE}{ANSWER_OPEN}{action}{ANSWER_CLOSE}"


def yes_no(thing: str, where: str, yes: bool) -> str:
    """The answer to "Is there a ``thing`` ``where``?"."""
    return f"Yes, there is a {thing} {where}." if yes else f"No, there is no {thing} {where}."


def with_text(description: str, question: str, rng: np.random.Generator, p: float) -> str:
    """``question``, after the description with probability ``p`` (else the image must
    answer it)."""
    return f"{description}\n{question}" if rng.random() < p else question
