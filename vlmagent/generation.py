"""The generating policy's sampler, and the teacher-forced log-probabilities PPO trains.

A generating policy (``--policy generate``) writes a reasoning and its action
(:mod:`vlmagent.answers`) instead of scoring every action (Eq. 1). Its log-probability
of a written sequence ``y = (y_1 .. y_n)`` is

    log pi(y | s) = sum_j  w_j * log p~(y_j | s, y_<j),   w_j = lambda on reasoning tokens, 1 else

where ``p~`` is the model's next-token distribution after :func:`warp` (temperature, then
top-p): the distribution the sampler really draws from, so the PPO ratio is a ratio of
true sampling probabilities. The reasoning tokens are those before the ``<answer>`` tag;
``lambda`` (``--reasoning-weight``, RL4VLM's lambda) is 1 by default: every token counts
alike. Sampling goes through the model's own ``generate`` (KV cache, each family's
positions, masks and image inputs handled by transformers, prompts left-padded), with a
:class:`TokenSampler` as its only logits processor: it draws each row's token from the
warped distribution with the row's own ``torch.Generator`` and hands ``generate`` a
one-hot score, so ``generate`` runs greedy decoding of tokens chosen here. That gives

- the sampler's log-probabilities, kept as it draws (:attr:`Generated.sampler_logprob`);
- results that do not depend on how episodes are batched (each episode's generator);
- no hidden processor: the model's ``generation_config`` (a checkpoint's repetition
  penalty, top-k, temperature) is swapped for a blank one during the call.

PPO's log-probabilities come from teacher forcing the written tokens through the
scorer's packed forward (:meth:`vlmagent.scoring.ActionScorer.continuation_logprobs`)
with the same :func:`warp`; a test checks they equal the sampler's in fp32.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import torch

from vlmagent.answers import ANSWER_CLOSE, ANSWER_OPEN, ParsedAnswer

#: A token log-probability floor in teacher forcing: a token outside the updated
#: policy's top-p nucleus has probability 0 (log -inf); the floor keeps the PPO ratio at
#: ~0 with a zero gradient instead of an inf in the losses' KL estimates.
LOGPROB_FLOOR = -1e4


def warp(logits: torch.Tensor, temperature: float = 1.0, top_p: float = 1.0,
         banned: Sequence[int] = ()) -> torch.Tensor:
    """Next-token log-probabilities (N, V) from logits (N, V): the ``banned`` tokens (image
    placeholders, :func:`banned_token_ids`) removed, divided by ``temperature``, then only
    the smallest set of most likely tokens whose probability reaches ``top_p`` kept (the
    others -inf), renormalised. The sampler and teacher forcing both use it."""
    logits = logits.float()
    if banned:
        logits = logits.index_fill(-1, torch.tensor(list(banned), device=logits.device),
                                   float("-inf"))
    logp = (logits / temperature).log_softmax(-1)
    if top_p >= 1.0:
        return logp
    sorted_lp, order = logp.sort(-1, descending=True)
    before = sorted_lp.exp().cumsum(-1) - sorted_lp.exp()  # mass of the more likely tokens
    drop_sorted = before >= top_p  # the most likely token is always kept (before = 0)
    drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
    return logp.masked_fill(drop, float("-inf")).log_softmax(-1)


@dataclass(frozen=True)
class Generated:
    """One written output of the generating policy and what was read from it."""

    #: The written token ids, up to and including the token that ended it (an end of
    #: turn or of sequence, or the one completing ``</answer>``), or ``max_new_tokens`` of
    #: them when it was cut off.
    tokens: tuple[int, ...]
    #: The decoded text (special tokens dropped).
    text: str
    #: What :func:`vlmagent.answers.parse_answer` read from ``text``.
    parsed: ParsedAnswer
    #: The env action taken: the parsed one, or the fallback on an invalid step.
    action: int
    #: How many leading tokens are reasoning (before ``<answer>``; all when it has none).
    reasoning_tokens: int
    #: log pi(y | s) as the sampler drew it (the weighted sum of the module docstring).
    sampler_logprob: float

    @property
    def valid(self) -> bool:
        return self.parsed.valid


class TokenSampler:
    """A ``generate`` logits processor that draws each row's next token itself (module
    docstring): from :func:`warp`'s distribution with ``generators[row]`` (or the most
    likely token when ``greedy``), returning scores that make ``generate``'s greedy
    choice that token. Keeps each step's tokens and their log-probabilities. A row that
    ``stop`` says has ended draws nothing more (``generate`` pads it), so a row's draws do
    not depend on how long the other rows of its batch run."""

    def __init__(self, generators: Sequence[torch.Generator] | None, temperature: float,
                 top_p: float, greedy: bool, banned: Sequence[int] = (),
                 stop: StopAtEnd | None = None) -> None:
        self.generators = generators
        self.temperature, self.top_p, self.greedy = temperature, top_p, greedy
        self.banned = list(banned)
        self.stop = stop
        self.logprobs: list[torch.Tensor] = []  # per step (B,)

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        logp = warp(scores, self.temperature, self.top_p, self.banned)  # (B, V)
        tokens = logp.argmax(-1)
        if not self.greedy:
            probs = logp.exp().cpu()
            ended = self.stop.lengths if self.stop is not None else [None] * len(probs)
            for b, g in enumerate(self.generators):
                if ended[b] is None:
                    tokens[b] = torch.multinomial(probs[b], 1, generator=g)[0]
        self.logprobs.append(logp.gather(-1, tokens[:, None]).squeeze(-1).detach().cpu())
        out = torch.full_like(scores, float("-inf"))
        return out.scatter(-1, tokens[:, None], 0.0)


class StopAtEnd:
    """A ``generate`` stopping criterion: a row ends at an end token (``stop_ids``) or
    once its text holds ``</answer>``; records each row's written length."""

    def __init__(self, tokenizer: Any, stop_ids: set[int], prompt_len: int, batch: int) -> None:
        self.tokenizer = tokenizer
        self.stop_ids = stop_ids
        self.prompt_len = prompt_len
        self.lengths: list[int | None] = [None] * batch

    def __call__(self, input_ids: torch.Tensor, scores: Any, **kwargs: Any) -> torch.Tensor:
        n = input_ids.shape[1] - self.prompt_len
        done = torch.zeros(input_ids.shape[0], dtype=torch.bool, device=input_ids.device)
        for b in range(input_ids.shape[0]):
            if self.lengths[b] is None:
                last = int(input_ids[b, -1])
                # The written tokens only (the prompt's instruction names the tags too);
                # every token of the tag holds at least one of its characters.
                written = input_ids[b, self.prompt_len:][-len(ANSWER_CLOSE):]
                tail = self.tokenizer.decode(written.tolist())
                if last in self.stop_ids or ANSWER_CLOSE in tail:
                    self.lengths[b] = n
            done[b] = self.lengths[b] is not None
        return done


def stop_token_ids(hf_model: Any, tokenizer: Any) -> set[int]:
    """The tokens that end a written output: the model's end-of-sequence ids (its
    ``generation_config``, which lists chat models' end-of-turn tokens) and the
    tokenizer's, and the end-of-turn markers the chat formats use when the vocabulary has
    them."""
    ids: set[int] = set()
    for source in (getattr(hf_model, "generation_config", None), hf_model.config, tokenizer):
        eos = getattr(source, "eos_token_id", None)
        if eos is not None:
            ids.update([eos] if isinstance(eos, int) else eos)
    vocab = tokenizer.get_vocab()
    for marker in ("<|im_end|>", "<end_of_turn>", "<end_of_utterance>", "<|eot_id|>"):
        if marker in vocab:
            ids.add(int(vocab[marker]))
    return ids


def banned_token_ids(hf_model: Any, tokenizer: Any, image_text: str) -> list[int]:
    """The tokens a written output may not hold: the image (and video) placeholders and
    the markers around them. Written, they would make the teacher-forced sequence hold
    more image tokens than the image has features (a model's forward then fails)."""
    ids: set[int] = set()
    cfg = hf_model.config
    for key in ("image_token_id", "image_token_index", "video_token_id", "boi_token_index",
                "eoi_token_index", "vision_start_token_id", "vision_end_token_id"):
        value = getattr(cfg, key, None)
        if isinstance(value, int) and value >= 0:
            ids.add(value)
    vocab = tokenizer.get_vocab()
    for marker in re.findall(r"<[^<>]+>", image_text) + ["<image>"]:
        if marker in vocab:
            ids.add(int(vocab[marker]))
    size = hf_model.get_output_embeddings().weight.shape[0]
    return sorted(i for i in ids if i < size)


@contextmanager
def blank_generation_config(hf_model: Any, **settings: Any):
    """``hf_model.generation_config`` replaced by one with only ``settings`` for the
    duration (no repetition penalty, top-k or temperature from a checkpoint)."""
    from transformers import GenerationConfig

    before = hf_model.generation_config
    hf_model.generation_config = GenerationConfig(**settings)
    try:
        yield hf_model.generation_config
    finally:
        hf_model.generation_config = before


def reasoning_length(tokenizer: Any, tokens: Sequence[int]) -> int:
    """How many leading tokens of ``tokens`` come before the ``<answer>`` tag (all of
    them when there is none): the reasoning part that ``--reasoning-weight`` weighs."""
    text = ""
    for j in range(len(tokens)):
        text = tokenizer.decode(list(tokens[: j + 1]))
        if ANSWER_OPEN in text:
            # The token that completes "<answer>" belongs to the answer.
            return j - _tag_tokens(tokenizer, tokens[: j + 1]) + 1
    return len(tokens)


def _tag_tokens(tokenizer: Any, tokens: Sequence[int]) -> int:
    """How many trailing tokens of ``tokens`` the ``<answer>`` tag spans (>= 1)."""
    for k in range(1, len(tokens) + 1):
        if ANSWER_OPEN in tokenizer.decode(list(tokens[-k:])):
            return k
    return 1


def token_weights(reasoning: int, length: int, weight: float) -> torch.Tensor:
    """(length,) ``weight`` on the first ``reasoning`` tokens, 1 on the others."""
    w = torch.ones(length)
    w[:reasoning] = weight
    return w
