"""Prompt assembly: the image, the state prompt, then one action prompt per action.

Defaults are the paper's (Fig. 1). With a chat template the user turn holds the image
and the state prompt and the assistant turn is *prefilled* with the action prompt
(generation prompt + action prompt, no end-of-turn after it), so each prompt ends
with the action text and all prompts of a state share everything before the action.
Without a chat template the format is ``User: ...\\nAssistant: ...``; for Idefics v1
(the instruct checkpoint's own format) an ``<end_of_utterance>`` closes the user turn
when the tokenizer has that token.

Every prompt records character positions (where the action and the state prompt
end), because scoring finds the action's own tokens by character offsets, not by
re-tokenizing pieces (which would get BPE merges at the boundary wrong).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from vlmagent.answers import DEFAULT_INSTRUCTION, instruction
from vlmagent.errors import VlmAgentError
from vlmagent.models.families import Family

DEFAULT_STATE_TEMPLATE = (
    "I am the agent in this minigrid world. {} Avoid the traps! What's the next best action?"
)
DEFAULT_ACTION_TEMPLATE = "Based on the information provided, the next best action would be to {}"


@dataclass(frozen=True)
class Prompt:
    """One (state, action) prompt, exactly as the tokenizer gets it."""

    #: The full text (image placeholder included).
    text: str
    #: Character span of the action's own text inside ``text``.
    action_start: int
    action_end: int
    #: Character index just after the state prompt (the value head reads the token
    #: holding the state prompt's last character).
    state_end: int
    #: Whether ``text`` holds the image placeholder.
    has_image: bool
    #: Whether the tokenizer should add its special tokens (False when the text already
    #: starts with them, e.g. from a chat template).
    add_special_tokens: bool


@dataclass(frozen=True)
class GenerationPrompt:
    """The prompt a generating policy continues (:meth:`PromptBuilder.generation_prompt`)."""

    #: The full text, up to where the model starts writing.
    text: str
    #: Character index just after the state prompt.
    state_end: int
    has_image: bool
    add_special_tokens: bool


def _check_template(template: str, what: str) -> None:
    if template.count("{}") != 1:
        raise VlmAgentError(f"the {what} template must contain exactly one {{}} placeholder: "
                            f"{template!r}")


class PromptBuilder:
    """Builds the prompts of a model family with the user's templates and ablations."""

    def __init__(
        self,
        processor: Any,
        family: Family,
        *,
        state_template: str = DEFAULT_STATE_TEMPLATE,
        action_template: str = DEFAULT_ACTION_TEMPLATE,
        use_image: bool = True,
        use_text: bool = True,
    ) -> None:
        _check_template(state_template, "state")
        _check_template(action_template, "action")
        if not use_image and not use_text and "{}" == state_template.strip():
            raise VlmAgentError("--no-image with --no-text leaves the model nothing to see")
        self.processor = processor
        self.tokenizer = getattr(processor, "tokenizer", processor)
        self.family = family
        self.state_template = state_template
        self.action_template = action_template
        # Text-only models never get the image.
        self.use_image = bool(use_image and family.is_vlm)
        self.use_text = use_text
        self.chat_template = getattr(processor, "chat_template", None) or getattr(
            self.tokenizer, "chat_template", None
        )
        self._has_eou = "<end_of_utterance>" in self.tokenizer.get_vocab()

    def state_prompt(self, text: str) -> str:
        """The state prompt for one description (empty description under ``--no-text``)."""
        if not self.use_text:
            # Drop the placeholder and the space around it rather than leave "  ".
            return re.sub(r"\s*\{\}\s*", " ", self.state_template).strip()
        return self.state_template.format(text)

    def _user_turn_chat(self, state: str) -> str:
        if self.family.is_vlm:
            content: Any = ([{"type": "image"}] if self.use_image else []) + [
                {"type": "text", "text": state}
            ]
        else:
            content = state
        messages = [{"role": "user", "content": content}]
        owner = self.processor if getattr(self.processor, "chat_template", None) else self.tokenizer
        try:
            return owner.apply_chat_template(messages, tokenize=False, add_generation_prompt=True)
        except Exception as err:  # jinja errors: the template does not take this format
            raise VlmAgentError(f"the model's chat template failed: {err}") from err

    def _user_turn_plain(self, state: str) -> str:
        image = self.family.image_text if self.use_image else ""
        if self.family.name == "idefics":
            # Idefics v1's processor writes "<s>User:<image tokens>text"; we do the same,
            # plus the instruct model's end-of-utterance marker when it has one.
            bos = self.tokenizer.bos_token or ""
            eou = "<end_of_utterance>" if self._has_eou else ""
            sep = "" if image else " "
            return f"{bos}User:{image}{sep}{state}{eou}\nAssistant:"
        sep = "" if image else " "
        return f"User:{image}{sep}{state}\nAssistant:"

    def _idefics_chat_fixup(self, head: str) -> str:
        # Idefics v1 templates write a bare "<image>"; the model was trained on
        # "<fake_token_around_image><image><fake_token_around_image>" after "<s>", which
        # its processor (and so we) must write.
        if self.use_image and "<fake_token_around_image>" not in head:
            head = head.replace("<image>", self.family.image_text)
        bos = self.tokenizer.bos_token or ""
        return head if head.startswith(bos) else bos + head

    def _head(self, user: str) -> tuple[str, bool]:
        """The text up to the assistant's turn for the user turn ``user``, and whether the
        tokenizer adds its special tokens to it."""
        if self.chat_template:
            head = self._user_turn_chat(user)
            if not self.family.processor_expands_image:
                head = self._idefics_chat_fixup(head)
            return head, False
        # The Idefics v1 head carries its own <s>, as its processor does.
        return self._user_turn_plain(user), self.family.name != "idefics"

    def build(self, text: str, actions: Sequence[str]) -> list[Prompt]:
        """One :class:`Prompt` per action for one state description."""
        state = self.state_prompt(text)
        head, add_special = self._head(state)
        pos = head.rfind(state) if state else -1
        state_end = pos + len(state) if pos >= 0 else len(head)
        # The assistant turn starts with a space unless the header ends in whitespace.
        head = head if head[-1:].isspace() else head + " "
        before, after = self.action_template.split("{}")
        prompts = []
        for action in actions:
            start = len(head) + len(before)
            prompts.append(Prompt(
                text=head + before + action + after,
                action_start=start,
                action_end=start + len(action),
                state_end=state_end,
                has_image=self.use_image,
                add_special_tokens=add_special,
            ))
        return prompts

    def generation_prompt(self, text: str, actions: Sequence[str],
                          template: str = DEFAULT_INSTRUCTION) -> GenerationPrompt:
        """The prompt of a generating policy for one state description: the same image and
        state prompt as :meth:`build`'s, then the instruction to think and answer in the
        format of :mod:`vlmagent.answers` (naming ``actions``) in the same user turn, up to
        the opening of the assistant's turn, where the model writes."""
        state = self.state_prompt(text)
        ask = instruction(actions, template)
        user = f"{state} {ask}" if state else ask
        head, add_special = self._head(user)
        pos = head.rfind(user)
        state_end = pos + len(state) if state and pos >= 0 else len(head)
        return GenerationPrompt(head, state_end, self.use_image, add_special)

    def describe(self) -> dict[str, Any]:
        return {
            "state_template": self.state_template,
            "action_template": self.action_template,
            "use_image": self.use_image,
            "use_text": self.use_text,
            "chat_template": bool(self.chat_template),
        }
