"""Tiny random-weight models of every supported family, built in-process.

For tests, benchmarks and the GPU check (and the bundled model's pretraining, which
starts from the tiny Idefics builder); not part of the runtime API.

There is no model hub in tests (and no tokenizer file on disk), so each tiny model gets
a small byte-level BPE tokenizer trained here, in about 0.1 s, on a corpus that covers
the environments' description vocabulary and the default prompt templates (so the
action texts tokenize into a few realistic multi-character tokens, not single bytes).
Model, tokenizer and processor are written with ``save_pretrained`` so the directory
loads through exactly the same ``--model DIR`` path as a downloaded checkpoint.

Departures from a real checkpoint, all deliberate:
- Idefics v1 uses ``alpha_initializer="ones"``: the library default ``"zeros"`` makes
  the gated cross-attention a no-op, so the image would have no effect on the scores.
  ``freeze_*_layers`` are off so ``requires_grad`` is not silently changed on load.
- Image sizes are tiny (32 px, 8 px patches) and no image splitting is done, so an
  image costs a handful of tokens.
- Chat templates: the tiny Idefics v1 has none (the paper's ``User:/Assistant:``
  format is used, as for the real ``idefics-9b-instruct``); the other families get a
  small template in the style of their real ones.
"""

from __future__ import annotations

import json
import random
from dataclasses import dataclass
from pathlib import Path

from vlmagent.errors import VlmAgentError
from vlmagent.prompts import DEFAULT_ACTION_TEMPLATE, DEFAULT_STATE_TEMPLATE

__all__ = [
    "QWEN_FAMILIES",
    "SIZES",
    "TINY_FAMILIES",
    "TOKENIZER_SPLITS",
    "TinySize",
    "build_gemma3",
    "build_idefics",
    "build_qwen_vl",
    "build_tiny_model",
    "build_tokenizer",
    "description_corpus",
    "image_specials",
]

TINY_FAMILIES = ("idefics", "idefics2", "idefics3", "smolvlm", "llava", "llama",
                 "qwen2_vl", "qwen2_5_vl", "qwen3_vl", "gemma3")
QWEN_FAMILIES = ("qwen2_vl", "qwen2_5_vl", "qwen3_vl")

# Special tokens the processors look up. Idefics3 also resolves <global-img> and the
# <row_i_col_j> tile tags even when image splitting is off.
_BASE_SPECIALS = ["<pad>", "<s>", "</s>", "<unk>"]
_IMAGE_SPECIALS = ["<image>", "<fake_token_around_image>", "<end_of_utterance>"]
_IDEFICS3_SPECIALS = ["<global-img>"] + [
    f"<row_{i}_col_{j}>" for i in range(1, 7) for j in range(1, 7)
]
_QWEN_SPECIALS = ["<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>"]
# Gemma3Processor reads these as tokenizer attributes (``tokenizer.boi_token`` ...).
_GEMMA3_NAMED = {"boi_token": "<start_of_image>", "eoi_token": "<end_of_image>",
                 "image_token": "<image_soft_token>"}
_GEMMA3_SPECIALS = [*_GEMMA3_NAMED.values(), "<start_of_turn>", "<end_of_turn>"]


@dataclass(frozen=True)
class TinySize:
    """Width/depth of a tiny model (text and vision towers share them)."""

    hidden: int = 64
    layers: int = 2
    heads: int = 4
    intermediate: int = 128
    vocab_size: int = 1024


#: Named sizes: "tiny" for tests (~0.3M parameters); "20m" for bench/scoring.py.
SIZES: dict[str, TinySize] = {
    "tiny": TinySize(),
    "20m": TinySize(hidden=384, layers=4, heads=6, intermediate=1024, vocab_size=2048),
}

# Chat templates in the style of each family's real one (user turn = image + text).
_IDEFICS_STYLE_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{{ message['role'] | capitalize }}:"
    "{% if message['content'] is string %}{{ ' ' + message['content'] }}{% else %}"
    "{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<image>{% else %}{{ ' ' + part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_utterance>\n{% endfor %}"
    "{% if add_generation_prompt %}Assistant:{% endif %}"
)
_LLAVA_STYLE_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "{{ message['role'] | upper }}: "
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<image>\n{% else %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %} {% endfor %}"
    "{% if add_generation_prompt %}ASSISTANT:{% endif %}"
)
# Qwen-VL turns: <|im_start|>role ... <|im_end|>, the image as
# <|vision_start|><|image_pad|><|vision_end|>.
_QWEN_VL_TURN = (
    "<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}{% else %}"
    "{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif part['type'] == 'text' %}{{ part['text'] }}{% endif %}"
    "{% endfor %}{% endif %}<|im_end|>\n{% endfor %}"
    "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
# Qwen2-VL / Qwen2.5-VL: a default system turn first.
_QWEN2_VL_STYLE_TEMPLATE = (
    "{% for message in messages %}"
    "{% if loop.first and message['role'] != 'system' %}"
    "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n{% endif %}"
    + _QWEN_VL_TURN
)
# Qwen3-VL: the same turns without the default system turn.
_QWEN3_VL_STYLE_TEMPLATE = "{% for message in messages %}" + _QWEN_VL_TURN
_GEMMA3_STYLE_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "<start_of_turn>{{ 'model' if message['role'] == 'assistant' else message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] | trim }}{% else %}"
    "{% for part in message['content'] %}"
    "{% if part['type'] == 'image' %}<start_of_image>"
    "{% elif part['type'] == 'text' %}{{ part['text'] | trim }}{% endif %}"
    "{% endfor %}{% endif %}<end_of_turn>\n{% endfor %}"
    "{% if add_generation_prompt %}<start_of_turn>model\n{% endif %}"
)
_LLAMA_STYLE_TEMPLATE = (
    "{{ bos_token }}{% for message in messages %}"
    "<|{{ message['role'] }}|>\n{{ message['content'] }}</s>\n{% endfor %}"
    "{% if add_generation_prompt %}<|assistant|>\n{% endif %}"
)


def description_corpus(n: int = 3000, seed: int = 0) -> list[str]:
    """Sentences in the style of the environments' descriptions and the default prompts.

    Generated, not read from the env package, so tokenizer training has no dependency on
    (and does not change with) the environments; the vocabulary is the same.
    """
    rng = random.Random(seed)
    colors = ["red", "green", "blue", "purple", "yellow", "grey"]
    objects = ["key", "ball", "box", "door", "wall", "trap", "goal"]
    compass = ["north", "south", "east", "west", "north-east", "north-west",
               "south-east", "south-west"]
    relative = ["ahead of me", "behind me", "to my left", "to my right",
                "ahead of me to the right", "ahead of me to the left",
                "behind me to the right", "behind me to the left"]
    minigrid_actions = ["move forward", "pick up", "move left", "move right", "move back"]
    lake_actions = ["move west", "move south", "move east", "move north"]
    missions = ["get a {c} {o}", "go to the {c} {o}", "pick up the {c} {o}",
                "you must fetch a {c} {o}", "fetch a {c} {o}", "go to a {c} {o}"]
    state_tpl, action_tpl = DEFAULT_STATE_TEMPLATE, DEFAULT_ACTION_TEMPLATE

    def steps(k: int) -> str:
        return f"{k} step" if k == 1 else f"{k} steps"

    out: list[str] = []
    for _ in range(n):
        kind = rng.random()
        if kind < 0.35:
            lines = [f"I took action {rng.choice(['noop'] + lake_actions)}.", "I see:"]
            for _ in range(rng.randint(1, 4)):
                thing = rng.choice(["a wall", "a trap", "the goal"])
                lines.append(f"- {thing} {steps(rng.randint(1, 14))} to my {rng.choice(compass)}")
            text = "\n".join(lines)
        elif kind < 0.75:
            color, obj = rng.choice(colors), rng.choice(objects[:4])
            lines = [
                "Possible game actions are: " + ", ".join(minigrid_actions) + ".",
                "My mission is: " + rng.choice(missions).format(c=color, o=obj) + ".",
                "I see:",
            ]
            for _ in range(rng.randint(1, 4)):
                thing = f"a {rng.choice(colors)} {rng.choice(objects[:5])}"
                lines.append(f"- {thing} {steps(rng.randint(1, 7))} {rng.choice(relative)}")
            carrying = rng.choice(["nothing", f"a {rng.choice(colors)} {rng.choice(objects[:3])}"])
            lines.append(f"I am carrying {carrying}.")
            text = "\n".join(lines)
        else:
            text = ""
        prompt = state_tpl.format(text) if text else state_tpl.format("")
        action = action_tpl.format(rng.choice(minigrid_actions + lake_actions))
        # The chat formats of the tiny models' templates, so their markers merge too.
        fmt = rng.randrange(4)
        if fmt == 0:
            out.append(f"User: {prompt}\nAssistant: {action}")
        elif fmt == 1:
            out.append(f"User: {prompt}<end_of_utterance>\nAssistant: {action}")
        elif fmt == 2:
            out.append(f"USER: \n{prompt} ASSISTANT: {action}")
        else:
            out.append(f"<|user|>\n{prompt}</s>\n<|assistant|>\n{action}")
    return out


def image_specials(family: str) -> list[str]:
    """The special tokens a family's processor looks up (none for text-only models)."""
    if family == "llama":
        return []
    extra = list(_IMAGE_SPECIALS)
    if family in ("idefics3", "smolvlm"):
        extra += _IDEFICS3_SPECIALS
    if family in QWEN_FAMILIES:
        extra += _QWEN_SPECIALS
    if family == "gemma3":
        extra += _GEMMA3_SPECIALS
    return extra


#: How :func:`build_tokenizer` cuts text into the chunks BPE merges within.
#: ``words``: GPT-2's rule (a token never crosses a space; on the gridworld corpus, whose
#: vocabulary is a few hundred words, BPE runs out of merges at ~560 entries, one per
#: word). ``phrases``: chunks end at newlines and punctuation (``.,:!?``), a number is a
#: chunk of its own (with its leading space), and a chunk starts before `` a `` / `` an ``,
#: so merges may cross spaces inside a phrase: `` a yellow ball``, `` 2``,
#: `` steps behind me to the right``. A state prompt has about half the tokens of
#: ``words``, but what must be compared across the prompt is hidden inside phrase tokens
#: (the mission `` go to the red ball`` and the object `` a red ball`` share no token, and
#: the action template merges with the action: `` the next best action would be to move
#: left`` is one token); a model pretrained on it generalizes cloned labels far less
#: (README, "Why the policy could not be moved"). ``concepts`` (the bundled model's):
#: ``phrases``, except that every :data:`CONCEPT_WORDS` word (a color, an object, a
#: direction, an action word) is a token of its own, so the function words between them
#: merge (`` of me to the``, `` the next best action would be to``) while what the policy
#: compares stays one shared token: `` red`` `` ball`` in the mission and in the list,
#: `` left`` in "to my left" and in "move left"; an action always starts a token.
TOKENIZER_SPLITS = ("words", "phrases", "concepts")

#: The words :data:`TOKENIZER_SPLITS`' ``concepts`` keeps as tokens of their own: MiniGrid's
#: colors and objects, FrozenLake's cells, egocentric and compass directions, and the
#: words of the paper's macro actions and MiniGrid's native ones.
CONCEPT_WORDS = (
    "red", "green", "blue", "purple", "yellow", "grey",
    "key", "ball", "box", "door", "wall", "goal", "trap", "lava",
    "left", "right", "ahead", "behind", "forward", "back", "north", "south", "east", "west",
    "move", "pick up", "drop", "toggle", "done", "turn", "nothing", "carrying",
)


def _pre_tokenizer(split: str):
    from tokenizers import Regex, pre_tokenizers

    if split == "words":
        return pre_tokenizers.ByteLevel(add_prefix_space=False)
    if split == "phrases":
        return pre_tokenizers.Sequence([
            pre_tokenizers.Split(Regex(r"\n|[.,:!?]"), "isolated"),
            pre_tokenizers.Split(Regex(r" ?[0-9]+"), "isolated"),
            pre_tokenizers.Split(Regex(r" (?=(?:a|an) )"), "merged_with_next"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ])
    if split == "concepts":
        words = "|".join(CONCEPT_WORDS)
        return pre_tokenizers.Sequence([
            pre_tokenizers.Split(Regex(r"\n|[.,:!?]"), "isolated"),
            pre_tokenizers.Split(Regex(r" ?[0-9]+"), "isolated"),
            pre_tokenizers.Split(Regex(rf" ?\b(?:{words})\b"), "isolated"),
            pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False),
        ])
    raise VlmAgentError(f"unknown tokenizer split {split!r}; choose {', '.join(TOKENIZER_SPLITS)}")


def build_tokenizer(
    vocab_size: int = 1024,
    extra_specials: list[str] | None = None,
    seed: int = 0,
    texts: list[str] | None = None,
    named_specials: dict[str, str] | None = None,
    split: str = "words",
    min_frequency: int = 0,
):
    """A byte-level BPE ``PreTrainedTokenizerFast`` trained on ``texts`` (default:
    :func:`description_corpus`). ``named_specials`` become tokenizer attributes
    (``{"boi_token": "<start_of_image>"}`` -> ``tok.boi_token``, ``tok.boi_token_id``),
    saved with it; their tokens must be in ``extra_specials``. ``split`` is how text is
    cut before merging (:data:`TOKENIZER_SPLITS`); ``min_frequency`` is the fewest
    occurrences a merge needs.

    Byte-level, so any text (including characters the corpus never saw) is encodable;
    fast, so ``return_offsets_mapping`` works for scoring.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    extra = list(extra_specials or [])
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = _pre_tokenizer(split)
    tok.decoder = decoders.ByteLevel()
    # Untrimmed offsets: a token's span includes its leading space, which scoring's
    # overlap test handles either way.
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=_BASE_SPECIALS + extra,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        min_frequency=min_frequency,
        show_progress=False,
    )
    tok.train_from_iterator(description_corpus(seed=seed) if texts is None else texts, trainer)
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<pad>",
        bos_token="<s>",
        eos_token="</s>",
        unk_token="<unk>",
        additional_special_tokens=extra,
        **({"extra_special_tokens": dict(named_specials)} if named_specials else {}),
    )


def _text_kwargs(size: TinySize, vocab: int, tok) -> dict:
    return dict(
        vocab_size=vocab,
        hidden_size=size.hidden,
        intermediate_size=size.intermediate,
        num_hidden_layers=size.layers,
        num_attention_heads=size.heads,
        num_key_value_heads=max(1, size.heads // 2),
        max_position_embeddings=2048,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
        tie_word_embeddings=False,
    )


def _vision_kwargs(size: TinySize, image_size: int, patch: int) -> dict:
    return dict(
        hidden_size=size.hidden,
        intermediate_size=size.intermediate,
        num_hidden_layers=size.layers,
        num_attention_heads=size.heads,
        image_size=image_size,
        patch_size=patch,
    )


def build_tiny_model(
    family: str,
    out_dir: Path | str,
    *,
    seed: int = 0,
    size: str | TinySize = "tiny",
    image_size: int = 32,
    patch_size: int = 8,
) -> Path:
    """Build a random-weight model of ``family`` plus its tokenizer/processor in ``out_dir``.

    Families: ``idefics`` (Idefics v1, the paper's model class), ``idefics2``,
    ``idefics3``, ``smolvlm`` (SmolVLM model class with an ``Idefics3Processor``),
    ``llava`` and ``llama`` (a text-only causal LM with a tokenizer). ``size`` is a name
    in :data:`SIZES` or a :class:`TinySize`. Returns ``out_dir``.
    """
    import torch

    if family not in TINY_FAMILIES:
        raise VlmAgentError(
            f"no tiny builder for family {family!r}; choose one of {', '.join(TINY_FAMILIES)}"
        )
    if isinstance(size, str):
        if size not in SIZES:
            raise VlmAgentError(f"unknown tiny size {size!r}; choose one of {', '.join(SIZES)}")
        size = SIZES[size]
    if image_size % patch_size:
        raise VlmAgentError("image_size must be a multiple of patch_size")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    tok = build_tokenizer(size.vocab_size, image_specials(family), seed=seed,
                          named_specials=_GEMMA3_NAMED if family == "gemma3" else None)
    vocab = len(tok)
    image_id = tok.convert_tokens_to_ids("<image>") if family != "llama" else None
    text_kw = _text_kwargs(size, vocab, tok)
    patches = (image_size // patch_size) ** 2

    # Weights depend only on the seed, not on whatever ran before in the process.
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model, processor = _build(family, size, tok, text_kw, image_id, image_size,
                                  patch_size, patches)

    model.save_pretrained(out)
    processor.save_pretrained(out)
    (out / "vlmagent_tiny.json").write_text(
        json.dumps({"family": family, "seed": seed, "size": size.__dict__,
                    "image_size": image_size, "patch_size": patch_size}, indent=1)
    )
    return out


def build_idefics(size: TinySize, tok, image_size: int = 32, patch_size: int = 8,
                  gate_init: str = "ones", cross_layer_interval: int = 1):
    """A random-weight Idefics v1 model of ``size`` and its processor around ``tok``.

    ``gate_init`` is the gated cross-attention's ``alpha_initializer``: ``"ones"`` (the
    default here) passes the image through from the start; ``"zeros"`` (the library's and
    Idefics-9B's) starts with the gate closed, the text model alone, and opens it as far as
    the image helps. ``cross_layer_interval``: a cross-attention block before every n-th
    decoder layer (Idefics-9B: 4).
    """
    from transformers import IdeficsConfig, IdeficsForVisionText2Text, IdeficsProcessor
    from transformers.models.idefics.image_processing_pil_idefics import (
        IdeficsImageProcessorPil,
    )

    cfg = IdeficsConfig(
        vocab_size=len(tok),
        additional_vocab_size=0,
        hidden_size=size.hidden,
        intermediate_size=size.intermediate,
        num_hidden_layers=size.layers,
        num_attention_heads=size.heads,
        alpha_initializer=gate_init,
        cross_layer_interval=cross_layer_interval,
        freeze_text_layers=False,
        freeze_vision_layers=False,
        pad_token_id=tok.pad_token_id,
        bos_token_id=tok.bos_token_id,
        eos_token_id=tok.eos_token_id,
        max_position_embeddings=2048,
        use_resampler=True,
        vision_config=dict(
            embed_dim=size.hidden,
            image_size=image_size,
            patch_size=patch_size,
            num_hidden_layers=size.layers,
            num_attention_heads=size.heads,
            intermediate_size=size.intermediate,
        ),
        perceiver_config=dict(
            resampler_n_latents=4,
            resampler_depth=1,
            # heads * head_dim == hidden, so every Linear has in_features >= 64 and
            # bitsandbytes 4-bit works on CPU.
            resampler_n_heads=size.heads,
            resampler_head_dim=size.hidden // size.heads,
        ),
    )
    model = IdeficsForVisionText2Text(cfg)
    processor = IdeficsProcessor(
        image_processor=IdeficsImageProcessorPil(image_size=image_size),
        tokenizer=tok,
        image_size=image_size,
    )
    return model, processor


def _build(family, size, tok, text_kw, image_id, image_size, patch_size, patches):
    """(model, processor-or-tokenizer) for one family; imports only what it needs."""
    if family == "idefics":
        return build_idefics(size, tok, image_size, patch_size)

    if family == "idefics2":
        from transformers import (
            Idefics2Config,
            Idefics2ForConditionalGeneration,
            Idefics2Processor,
        )
        from transformers.models.idefics2.image_processing_pil_idefics2 import (
            Idefics2ImageProcessorPil,
        )

        latents = 4
        cfg = Idefics2Config(
            text_config=dict(model_type="mistral", **text_kw),
            vision_config=_vision_kwargs(size, image_size, patch_size),
            perceiver_config=dict(
                hidden_size=size.hidden,
                resampler_n_latents=latents,
                resampler_depth=1,
                resampler_n_heads=size.heads,
                resampler_head_dim=size.hidden // size.heads,
                num_key_value_heads=size.heads,
            ),
            image_token_id=image_id,
            tie_word_embeddings=False,
        )
        model = Idefics2ForConditionalGeneration(cfg)
        ip = Idefics2ImageProcessorPil(
            do_image_splitting=False,
            size={"shortest_edge": image_size, "longest_edge": image_size},
        )
        processor = Idefics2Processor(
            image_processor=ip, tokenizer=tok, image_seq_len=latents,
            chat_template=_IDEFICS_STYLE_TEMPLATE,
        )
        return model, processor

    if family in ("idefics3", "smolvlm"):
        from transformers import Idefics3Processor
        from transformers.models.idefics3.image_processing_pil_idefics3 import (
            Idefics3ImageProcessorPil,
        )

        scale = 2
        if family == "idefics3":
            from transformers import Idefics3Config as Config
            from transformers import Idefics3ForConditionalGeneration as Model
        else:
            from transformers import SmolVLMConfig as Config
            from transformers import SmolVLMForConditionalGeneration as Model
        cfg = Config(
            text_config=dict(model_type="llama", **text_kw),
            vision_config=_vision_kwargs(size, image_size, patch_size),
            image_token_id=image_id,
            scale_factor=scale,
            tie_word_embeddings=False,
        )
        model = Model(cfg)
        ip = Idefics3ImageProcessorPil(
            do_image_splitting=False,
            size={"longest_edge": image_size},
            max_image_size={"longest_edge": image_size},
        )
        processor = Idefics3Processor(
            image_processor=ip, tokenizer=tok, image_seq_len=patches // (scale * scale),
            chat_template=_IDEFICS_STYLE_TEMPLATE,
        )
        return model, processor

    if family == "llava":
        from transformers import LlavaConfig, LlavaForConditionalGeneration, LlavaProcessor
        from transformers.models.llava.image_processing_pil_llava import (
            LlavaImageProcessorPil,
        )

        cfg = LlavaConfig(
            text_config=dict(model_type="llama", **text_kw),
            vision_config=dict(model_type="clip_vision_model", projection_dim=size.hidden,
                               **_vision_kwargs(size, image_size, patch_size)),
            image_token_index=image_id,
            image_seq_length=patches,
            vision_feature_select_strategy="default",
            vision_feature_layer=-2 if size.layers >= 2 else -1,
            tie_word_embeddings=False,
        )
        model = LlavaForConditionalGeneration(cfg)
        ip = LlavaImageProcessorPil(
            size={"shortest_edge": image_size},
            crop_size={"height": image_size, "width": image_size},
        )
        processor = LlavaProcessor(
            image_processor=ip, tokenizer=tok, patch_size=patch_size,
            vision_feature_select_strategy="default", num_additional_image_tokens=1,
            chat_template=_LLAVA_STYLE_TEMPLATE,
        )
        return model, processor

    if family in QWEN_FAMILIES:
        return build_qwen_vl(family, size, tok, text_kw)
    if family == "gemma3":
        return build_gemma3(size, tok, text_kw, image_size, patch_size)

    # family == "llama": a text-only causal LM; the "processor" is the tokenizer.
    from transformers import LlamaConfig, LlamaForCausalLM

    model = LlamaForCausalLM(LlamaConfig(**text_kw))
    tok.chat_template = _LLAMA_STYLE_TEMPLATE
    return model, tok


def build_qwen_vl(family: str, size: TinySize, tok, text_kw: dict):
    """A random Qwen2-VL / Qwen2.5-VL / Qwen3-VL and its processor around ``tok``.

    Patches of 4 px merged 2 x 2; ``min_pixels``/``max_pixels`` keep an image between
    16 x 16 and 64 x 64 px (sides rounded to multiples of 8), so a 40 x 40 image is a
    10 x 10 patch grid, 5 x 5 = 25 image tokens whose M-RoPE positions span only 5 steps
    (that difference from 1-D positions is what the exactness tests exercise).
    ``mrope_section`` splits the 8 rotary frequencies between time, height and width.
    The processor is :class:`vlmagent.models.processors.QwenVLImageProcessor` (the real
    ones cannot be built without torchvision); it saves the files a hub checkpoint has.
    """
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    from vlmagent.models.processors import QwenVLImageProcessor

    patch, merge = 4, 2
    ids = {name: tok.convert_tokens_to_ids(t) for name, t in (
        ("image_token_id", "<|image_pad|>"), ("video_token_id", "<|video_pad|>"),
        ("vision_start_token_id", "<|vision_start|>"),
        ("vision_end_token_id", "<|vision_end|>"))}
    head_dim = size.hidden // size.heads
    # Rotary frequencies: head_dim / 2, split (time, height, width).
    half = head_dim // 2
    section = [half - 2 * (half * 3 // 8), half * 3 // 8, half * 3 // 8]
    text = dict(text_kw, rope_parameters={"rope_type": "default", "rope_theta": 10000.0,
                                          "mrope_section": section})
    vision = dict(depth=size.layers, hidden_size=size.hidden, num_heads=size.heads,
                  patch_size=patch, spatial_merge_size=merge, temporal_patch_size=2)
    if family == "qwen2_vl":
        from transformers import Qwen2VLConfig as Config
        from transformers import Qwen2VLForConditionalGeneration as Model

        vision.update(embed_dim=size.hidden, hidden_size=size.hidden, mlp_ratio=2)
        template = _QWEN2_VL_STYLE_TEMPLATE
    elif family == "qwen2_5_vl":
        from transformers import Qwen2_5_VLConfig as Config
        from transformers import Qwen2_5_VLForConditionalGeneration as Model

        vision.update(intermediate_size=size.intermediate, out_hidden_size=size.hidden,
                      window_size=2 * patch * merge, fullatt_block_indexes=[size.layers - 1])
        template = _QWEN2_VL_STYLE_TEMPLATE
    else:
        from transformers import Qwen3VLConfig as Config
        from transformers import Qwen3VLForConditionalGeneration as Model

        text.update(head_dim=head_dim)
        text["rope_parameters"] = dict(text["rope_parameters"], mrope_interleaved=True)
        vision.update(intermediate_size=size.intermediate, out_hidden_size=size.hidden,
                      num_position_embeddings=64, deepstack_visual_indexes=[0])
        template = _QWEN3_VL_STYLE_TEMPLATE
    cfg = Config(text_config=text, vision_config=vision, tie_word_embeddings=False, **ids)
    model = Model(cfg)
    ip = Qwen2VLImageProcessorPil(patch_size=patch, merge_size=merge, temporal_patch_size=2,
                                  min_pixels=16 * 16, max_pixels=64 * 64)
    tok.chat_template = template
    return model, QwenVLImageProcessor(ip, tok, template)


def build_gemma3(size: TinySize, tok, text_kw: dict, image_size: int, patch_size: int):
    """A random Gemma 3 VLM and its (real) ``Gemma3Processor`` around ``tok``.

    Two layers, one sliding-window (window 24 tokens, shorter than the test prompts, so
    the sliding masks matter) and one global, as Gemma 3's 5:1 pattern in miniature.
    4 image tokens (the 4 x 4 patches average-pooled 2 x 2); the image projection, which
    the library initializes to zero, is drawn at random. ``final_logit_softcapping`` is
    set (0.5: strong for logits of up to about 1) although the model class does not apply
    it (see :mod:`vlmagent.models.families`): the exactness tests then show that scoring
    does as the model does.
    """
    import torch
    from transformers import Gemma3Config, Gemma3ForConditionalGeneration, Gemma3Processor
    from transformers.models.gemma3.image_processing_pil_gemma3 import Gemma3ImageProcessorPil

    tokens = 4
    head_dim = size.hidden // size.heads
    text = dict(text_kw, model_type="gemma3_text", head_dim=head_dim,
                query_pre_attn_scalar=head_dim, sliding_window=24,
                layer_types=["sliding_attention", "full_attention"][: size.layers]
                + ["full_attention"] * max(0, size.layers - 2),
                final_logit_softcapping=0.5)
    cfg = Gemma3Config(
        text_config=text,
        vision_config=dict(model_type="siglip_vision_model", vision_use_head=False,
                           **_vision_kwargs(size, image_size, patch_size)),
        mm_tokens_per_image=tokens,
        boi_token_index=tok.boi_token_id,
        eoi_token_index=tok.eoi_token_id,
        image_token_index=tok.image_token_id,
        tie_word_embeddings=False,
    )
    model = Gemma3ForConditionalGeneration(cfg)
    # The library starts the image projection at zero (images would have no effect).
    proj = model.model.multi_modal_projector.mm_input_projection_weight
    with torch.no_grad():
        proj.normal_(0.0, proj.shape[0] ** -0.5)
    ip = Gemma3ImageProcessorPil(size={"height": image_size, "width": image_size})
    processor = Gemma3Processor(image_processor=ip, tokenizer=tok, image_seq_length=tokens,
                                chat_template=_GEMMA3_STYLE_TEMPLATE)
    return model, processor
