"""The generating VLM policy (``--policy generate``): the model writes its reasoning and its
action, the action is read from the answer, PPO trains the written tokens.

The same model, LoRA adapters, value head, image and state prompt as the scoring policy
(:class:`~vlmagent.agents.vlm.VLMAgent`, whose weights and checkpoints it shares); only
the policy differs. Per step and env:

1. the generation prompt (:meth:`vlmagent.prompts.PromptBuilder.generation_prompt`) is
   continued by the model's ``generate`` (:mod:`vlmagent.generation`: KV cache, batched
   over envs, each row sampled with its own generator);
2. the answer is parsed (:func:`vlmagent.answers.parse_answer`); an output without a valid
   action is an *invalid step*: the env takes ``fallback_action`` and training subtracts
   ``--invalid-penalty`` from the step's reward;
3. the written tokens are teacher-forced through the scorer's packed forward: their
   (weighted) log-probability is the policy's ``log pi(y | s)``, and the value head reads
   the state prompt's last token from the same pass.

PPO's rollout keeps the written tokens (:attr:`Decision.samples`) and the update
teacher-forces them again under the current weights (:meth:`evaluate_full`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch

from vlmagent.agents.base import Choice, Decision, Inspection, Obs
from vlmagent.agents.config import VLMConfig
from vlmagent.agents.vlm import VLMAgent
from vlmagent.answers import normalize, parse_answer
from vlmagent.errors import VlmAgentError
from vlmagent.generation import (
    LOGPROB_FLOOR,
    Generated,
    StopAtEnd,
    TokenSampler,
    banned_token_ids,
    blank_generation_config,
    reasoning_length,
    stop_token_ids,
    token_weights,
    warp,
)
from vlmagent.scoring import EncodedStates


class GeneratingVLMAgent(VLMAgent):
    """A VLM that writes its action (module docstring)."""

    generates = True

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        names = [normalize(n) for n in self.action_names]
        fallback = normalize(self.cfg.fallback_action)
        if fallback and fallback not in names:
            raise VlmAgentError(f"the fallback action {self.cfg.fallback_action!r} is not one "
                                f"of the env's actions ({', '.join(self.action_names)})")
        #: The env action of an invalid step.
        self.fallback = names.index(fallback) if fallback else 0
        self.stop_ids = stop_token_ids(self.scorer.hf_model, self.scorer.tokenizer)
        #: Tokens the policy may not write (:func:`vlmagent.generation.banned_token_ids`).
        self.banned = banned_token_ids(self.scorer.hf_model, self.scorer.tokenizer,
                                       self.family.image_text)

    @property
    def score_name(self) -> None:  # type: ignore[override]
        return None

    # ------------------------------------------------------------------ prompts
    def generation_prompt(self, text: str) -> str:
        return self.prompts.generation_prompt(text, self.action_names, self.cfg.instruction).text

    def model_prompts(self, text: str) -> list[str]:
        return [self.generation_prompt(text)]

    def _encode_prompts(self, obs: Obs) -> EncodedStates:
        """The generation prompts of a batch, encoded (from the cache of recent states:
        the rollout and every update epoch encode the same states)."""
        texts = [str(t) for t in obs["text"]]
        images = obs.get("image") if self.prompts.use_image else None
        if self.prompts.use_image and images is None:
            raise VlmAgentError("this agent uses images but the observation has none")
        return self._encode(images, texts)

    def _encode_uncached(self, images: Any, texts: list[str]) -> EncodedStates:
        prompts = [self.prompts.generation_prompt(t, self.action_names, self.cfg.instruction)
                   for t in texts]
        return self.scorer.encode_generation(images, prompts)

    # ------------------------------------------------------------------ sampling
    def _generate_inputs(self, enc: EncodedStates) -> dict[str, Any]:
        """``generate``'s inputs for the prompts of ``enc``: left-padded ids and mask, the
        image inputs, and each family's extras (token types, Idefics v1's image mask)."""
        scorer, dev = self.scorer, self.device
        seqs = [row[0] for row in enc.seqs]
        width = max(len(s) for s in seqs)
        ids = torch.full((len(seqs), width), scorer._pad_id(), dtype=torch.long)
        mask = torch.zeros(len(seqs), width, dtype=torch.long)
        for b, s in enumerate(seqs):
            ids[b, width - len(s):] = torch.tensor(s)
            mask[b, width - len(s):] = 1
        inputs: dict[str, Any] = {"input_ids": ids.to(dev), "attention_mask": mask.to(dev)}
        if scorer.cross_attention is not None:
            img = torch.zeros(len(seqs), width, 1, dtype=torch.long)
            for b, m in enumerate(enc.image_masks):
                img[b, width - len(m[0]):, 0] = torch.tensor(m[0])
            inputs["image_attention_mask"] = img.to(dev)
            if enc.image_inputs is not None:
                inputs["pixel_values"] = enc.image_inputs["pixel_values"].to(dev, scorer._dtype)
            else:
                feats = scorer.cross_attention.features(None, len(seqs), scorer._dtype, dev)
                inputs[scorer.cross_attention.feature_key] = feats
        elif enc.image_inputs is not None:
            inputs.update(scorer._model_images(enc.image_inputs))
            if self.family.token_type_key:
                image = (ids == scorer._image_token_id()) & mask.bool()
                inputs[self.family.token_type_key] = image.long().to(dev)
        return inputs

    @torch.no_grad()
    def generate(self, obs: Obs, generators: Sequence[torch.Generator] | None,
                 greedy: bool = False) -> tuple[list[Generated], EncodedStates]:
        """Write one output per observation (row ``b`` sampled with ``generators[b]``, or
        greedily), parse it; returns the outputs and the prompts' encoding."""
        enc = self._encode_prompts(obs)
        inputs = self._generate_inputs(enc)
        b_count, width = inputs["input_ids"].shape
        cfg, tok = self.cfg, self.scorer.tokenizer
        stop = StopAtEnd(tok, self.stop_ids, width, b_count)
        sampler = TokenSampler(generators, cfg.temperature, cfg.top_p, greedy, self.banned,
                               stop)
        hf = self.scorer.hf_model
        pad = self.scorer._pad_id()
        from transformers import LogitsProcessorList, StoppingCriteriaList

        with blank_generation_config(hf, do_sample=False, num_beams=1, pad_token_id=pad,
                                     bos_token_id=tok.bos_token_id, eos_token_id=None,
                                     max_new_tokens=int(cfg.max_new_tokens)) as gen_cfg:
            out = self.peft_model.generate(
                **inputs, generation_config=gen_cfg,
                logits_processor=LogitsProcessorList([sampler]),
                stopping_criteria=StoppingCriteriaList([stop]),
            )
        written = out[:, width:].cpu()
        steps = torch.stack(sampler.logprobs, 1) if sampler.logprobs else torch.zeros(b_count, 0)
        results = []
        for b in range(b_count):
            n = stop.lengths[b] or written.shape[1]
            tokens = tuple(int(t) for t in written[b, :n])
            results.append(self._read(tokens, steps[b, :n]))
        return results, enc

    def _read(self, tokens: tuple[int, ...], token_logprobs: torch.Tensor) -> Generated:
        tok = self.scorer.tokenizer
        text = tok.decode(list(tokens), skip_special_tokens=True)
        parsed = parse_answer(text, self.action_names)
        reasoning = reasoning_length(tok, tokens)
        w = token_weights(reasoning, len(tokens), self.cfg.reasoning_weight)
        lp = float((w.double() * token_logprobs.double()).sum())
        action = parsed.action if parsed.valid else self.fallback
        return Generated(tokens, text, parsed, int(action), reasoning, lp)

    # ------------------------------------------------------------------ teacher forcing
    def sequence_logprobs(self, obs: Obs, samples: Sequence[Generated],
                          enc: EncodedStates | None = None
                          ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Teacher forcing of ``samples`` (one per observation) under the current weights:
        ``(log pi(y | s) (B,), mean per-token entropy (B,), value (B,))``, with gradients
        when grad mode is on."""
        enc = enc if enc is not None else self._encode_prompts(obs)
        full = self.scorer.with_continuations(enc, [s.tokens for s in samples])
        cfg = self.cfg
        lp, ent, out = self.scorer.continuation_logprobs(
            full, lambda logits: warp(logits, cfg.temperature, cfg.top_p, self.banned))
        lp = lp.clamp(min=LOGPROB_FLOOR)
        weights = torch.cat([token_weights(s.reasoning_tokens, len(s.tokens),
                                           cfg.reasoning_weight) for s in samples])
        weights = weights.to(lp.device)
        row = torch.cat([torch.full((len(s.tokens),), b, dtype=torch.long)
                         for b, s in enumerate(samples)]).to(lp.device)
        b_count = len(samples)
        logprob = torch.zeros(b_count, device=lp.device).index_add(0, row, weights * lp)
        counts = torch.tensor([len(s.tokens) for s in samples], device=lp.device)
        entropy = torch.zeros(b_count, device=lp.device).index_add(0, row, ent) / counts
        return logprob, entropy, self.value_head(self.critic_input(out, full))

    # ------------------------------------------------------------------ the agent interface
    @torch.no_grad()
    def decide(self, obs: Obs, greedy: bool = False) -> Decision:
        """Write, parse, and teacher-force (module docstring). The rows' generators are
        seeded from torch's global generator, so a resumed run draws the same."""
        seeds = torch.randint(0, 2**62, (len(obs["text"]),)).tolist()
        gens = [torch.Generator().manual_seed(int(s)) for s in seeds]
        samples, enc = self.generate(obs, gens, greedy)
        logprob, _, values = self.sequence_logprobs(obs, samples, enc)
        actions = torch.tensor([s.action for s in samples], dtype=torch.long)
        return Decision(actions, logprob.float().cpu(), values.float().cpu(), None, samples)

    def evaluate_full(self, obs: Obs, actions: torch.Tensor,
                      samples: Sequence[Any] | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, None]:
        if samples is None:
            raise VlmAgentError("the generating policy evaluates written outputs; the "
                                "rollout kept none")
        logprob, entropy, values = self.sequence_logprobs(obs, samples)
        return logprob, entropy, values.float(), None

    def choose(self, obs: Obs, generators: Sequence[torch.Generator], greedy: bool = False,
               inspect: bool = False) -> Choice:
        samples, enc = self.generate(obs, generators, greedy)
        seen = None
        if inspect:
            with torch.no_grad():
                _, _, values = self.sequence_logprobs(obs, samples, enc)
            texts = [str(t) for t in obs["text"]]
            seen = Inspection(
                probs=None, values=values.float().cpu(), scores=None,
                state_prompts=[self.state_prompt(t) for t in texts],
                model_prompts=[self.model_prompts(t) for t in texts],
                model_images=self.model_images(obs),
            )
        return Choice([s.action for s in samples], None, seen, samples)

    @torch.no_grad()
    def value(self, obs: Obs) -> torch.Tensor:
        enc = self._encode_prompts(obs)
        _, _, out = self.scorer.continuation_logprobs(enc, lambda x: x.log_softmax(-1))
        return self.value_head(self.critic_input(out, enc))

    def policy(self, obs: Obs) -> tuple[torch.Tensor, torch.Tensor]:
        raise VlmAgentError("the generating policy writes its action; it has no action "
                            "probabilities (use --policy score for them)")


class VLMPolicies:
    """Kind ``vlm`` of the agent registry (:data:`vlmagent.agents.AGENTS`): builds the
    policy that ``VLMConfig.policy`` names, the scoring :class:`VLMAgent` or the
    :class:`GeneratingVLMAgent`."""

    kind = "vlm"

    @staticmethod
    def agent_class(policy: str) -> type[VLMAgent]:
        return GeneratingVLMAgent if policy == "generate" else VLMAgent

    @classmethod
    def from_config(cls, cfg: Any, action_names: Sequence[str], *, seed: int = 0) -> VLMAgent:
        return cls.agent_class(cfg.policy).from_config(cfg, action_names, seed=seed)

    @classmethod
    def from_description(cls, description: dict[str, Any], *, seed: int = 0) -> VLMAgent:
        """Rebuild from ``describe()`` output (as :meth:`VLMAgent.from_description` does),
        the heads initialised from ``seed`` as :meth:`from_config` initialises them, so an
        agent rebuilt from a run's description starts where the run first started."""
        if "config" not in description or "action_names" not in description:
            raise VlmAgentError("the VLM agent description lacks 'config' or 'action_names'")
        return cls.from_config(VLMConfig.from_dict(description["config"]),
                               description["action_names"], seed=seed)
