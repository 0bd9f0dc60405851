"""Golden cases of the generating policy's answer parser (vlmagent.answers)."""

from __future__ import annotations

import pytest

from vlmagent.answers import REASONS, instruction, normalize, parse_answer
from vlmagent.envs import action_names

FETCH = action_names("fetch")  # move forward, pick up, move left, move right, move back


@pytest.mark.parametrize(
    ("text", "action", "answer", "reason"),
    [
        # valid, with and without the reasoning
        ("<think>the key is ahead</think><answer>move forward</answer>", 0, "move forward",
         "valid"),
        ("<answer>pick up</answer>", 1, "pick up", "valid"),
        # extra whitespace and case, inside the answer and around the tags
        ("<think>\nturn\n</think>\n<answer>  Move   LEFT \n</answer>  ", 2, "  Move   LEFT \n",
         "valid"),
        ("<answer>\tmove\nback</answer>", 4, "\tmove\nback", "valid"),
        # two actions in one answer
        ("<answer>move left, move forward</answer>", None, "move left, move forward",
         "unknown action"),
        ("<answer>move left</answer><answer>move right</answer>", None, None,
         "several answers"),
        # an action named in the reasoning only
        ("<think>I should move forward</think>", None, None, "no answer"),
        ("<think>pick up</think> pick up", None, None, "no answer"),
        # cut off before the closing tag (max new tokens reached)
        ("<think>go</think><answer>move forw", None, None, "no answer"),
        # empty output, empty answer
        ("", None, None, "no answer"),
        ("<answer>   </answer>", None, "   ", "empty answer"),
        # unknown action, punctuation, a FrozenLake action on Fetch
        ("<answer>jump</answer>", None, "jump", "unknown action"),
        ("<answer>move forward.</answer>", None, "move forward.", "unknown action"),
        ("<answer>move north</answer>", None, "move north", "unknown action"),
    ],
)
def test_golden_answers(text, action, answer, reason) -> None:
    parsed = parse_answer(text, FETCH)
    assert (parsed.action, parsed.answer, parsed.reason) == (action, answer, reason)
    assert parsed.valid == (action is not None)
    assert parsed.reason in REASONS


def test_every_action_of_every_env_parses_back_to_itself() -> None:
    for env in ("frozenlake", "fetch", "gotoredballgrey"):
        names = action_names(env)
        for i, name in enumerate(names):
            assert parse_answer(f"<think>x</think><answer>{name}</answer>", names).action == i


def test_the_instruction_names_every_action_in_the_answer_format() -> None:
    text = instruction(FETCH)
    assert "<think></think>" in text and "<answer></answer>" in text
    assert "move forward, pick up, move left, move right, move back" in text
    with pytest.raises(ValueError, match="actions"):
        instruction(FETCH, "no placeholder")


def test_action_names_that_collide_once_normalised_are_refused() -> None:
    assert normalize("  Move \t Up ") == "move up"
    with pytest.raises(ValueError, match="not distinct"):
        parse_answer("<answer>up</answer>", ["up", "UP"])


@pytest.mark.parametrize("family", ["idefics", "idefics2", "idefics3", "smolvlm", "llava",
                                    "llama", "qwen2_vl", "qwen2_5_vl", "qwen3_vl", "gemma3"])
def test_the_generation_prompt_is_the_action_prompts_head_with_the_instruction(
        tiny_model_dir, family) -> None:
    """Same image placeholder, chat format and state prompt as the scoring prompts; the
    instruction in the same user turn; it ends where the assistant starts writing."""
    from vlmagent.models.loading import load_model
    from vlmagent.prompts import PromptBuilder

    lm = load_model(str(tiny_model_dir(family)))
    builder = PromptBuilder(lm.processor, lm.family)
    text = "My mission is: get a yellow key.\nI see:\n- a red key 1 step ahead of me"
    gen = builder.generation_prompt(text, FETCH)
    plain = PromptBuilder(lm.processor, lm.family,
                          state_template=builder.state_template + " " + instruction(FETCH))
    scored = plain.build(text, ["pick up"])[0]
    head = scored.text[: scored.action_start - len(builder.action_template.split("{}")[0])]
    assert head.rstrip() == gen.text.rstrip()
    assert gen.add_special_tokens == scored.add_special_tokens
    assert gen.has_image == builder.use_image
    assert gen.text[: gen.state_end].endswith(builder.state_prompt(text))
    assert gen.text.count(lm.family.image_text) == (1 if builder.use_image else 0)
