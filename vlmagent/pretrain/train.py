"""Pretraining of the bundled ``vlmagent-tiny``: tokenizer and Idefics v1 model from scratch.

The model learns by plain teacher-forced language modelling: for every corpus sample
(:mod:`vlmagent.pretrain.corpus`), the mean log-likelihood of the answer's tokens given
the image and the prompt, in exactly the prompt format the agent uses at run time
(:class:`vlmagent.prompts.PromptBuilder`), computed by the agent's own scorer
(:class:`vlmagent.scoring.ActionScorer`, shared-prefix path, one "action" per sample = the
answer). So what pretraining optimises is, token for token, what zero-shot scoring reads.

Departures from a textbook LM pretraining run, all deliberate:
- Loss on the answer only (the prompt is context), as in instruction tuning; for the
  ``action`` task only on the action's own tokens, the agent's action template being
  context too (what Eq. 1 sums at run time).
- Images are rendered at the env's resolution and shrunk by the model's own image
  processor, the same pipeline as at run time.
- The tokenizer is a byte-level BPE trained on the corpus text itself (no other text exists).
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent import threads
from vlmagent.errors import VlmAgentError
from vlmagent.pretrain.recipe import BUNDLED, critic_config, resumed_stages, stage_configs
from vlmagent.provenance import provenance


@dataclass
class PretrainConfig:
    """Everything that determines a pretrained model (seeded: same config, same weights).
    The defaults are the bundled model's first stage; :meth:`bundled` is its whole recipe,
    what its ``pretrain.json`` records (``tests/test_bundled_model.py`` checks it)."""

    samples: int = 100_000
    """Corpus size (samples are drawn with replacement for each batch)."""
    steps: int = 5_500
    """Optimizer steps."""
    batch_size: int = 32
    """Samples per step."""
    lr: float = 2e-3
    """Peak AdamW learning rate (linear warm-up, then cosine decay to 10%)."""
    warmup: int = 100
    """Warm-up steps."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    seed: int = 0
    """Seeds the corpus, the tokenizer, the weights and the batch order."""
    hidden: int = 64
    """Width of the language model, vision tower and perceiver."""
    layers: int = 4
    """Depth of the language model and the vision tower."""
    heads: int = 4
    """Attention heads."""
    intermediate: int = 256
    """MLP width."""
    vocab_size: int = 4096
    """Largest BPE vocabulary (special tokens included); training stops earlier when no
    merge is left."""
    tokenizer_split: str = "concepts"
    """How the tokenizer cuts text before merging: ``words`` (a token never crosses a
    space) or ``phrases`` (merges cross spaces inside a phrase; about half the tokens per
    state); see :data:`vlmagent.testing.tiny.TOKENIZER_SPLITS`."""
    tokenizer_min_frequency: int = 10
    """The fewest corpus occurrences a BPE merge needs (rare phrases stay split)."""
    image_size: int = 32
    """Side of the model's input image (the processor shrinks env frames to this)."""
    patch_size: int = 8
    """Vision transformer patch size."""
    gate_init: str = "zeros"
    """How the gated cross-attention's gates start (Idefics ``alpha_initializer``):
    ``ones`` open, ``zeros`` closed (the text model alone at first: the bundled model's,
    since v5; open gates slowed the comparison Fetch needs, docs/experiments.md). From
    scratch only (an ``init`` model keeps its own)."""
    cross_layer_interval: int = 1
    """A cross-attention block before every n-th decoder layer (from scratch only)."""
    render_size: int = 224
    """Side at which corpus scenes are rendered (the envs' default observation size)."""
    log_every: int = 250
    """Steps between log lines."""
    value_coef: float = 0.0
    """Weight of the value head's squared error on the ``action`` samples' value targets
    (:attr:`vlmagent.pretrain.corpus.Sample.value`) in the loss; the head is shipped with
    the model (``value_head.safetensors``). 0: no value head."""
    decision_weight: float = 0.0
    """``generate`` samples: the weight of a second term, the answer's action given its
    reasoning (as an ``action`` sample scores it), beside the answer's token mean."""
    corpus_overrides: dict[str, Any] = field(default_factory=dict)
    """Fields of :class:`vlmagent.pretrain.corpus.CorpusConfig` to change."""
    init: str = ""
    """Continue from this model directory (its tokenizer and weights; the size fields are
    then ignored) instead of training a tokenizer and a model from scratch."""
    critic_steps: int = 0
    """Train a critic to ship with the model after its last stage, for that many steps
    (:mod:`vlmagent.pretrain.critic`: adapters of its own and a value head, on the last
    stage's corpus; what ``--critic adapter`` starts from); 0: none."""
    critic_options: dict[str, Any] = field(default_factory=dict)
    """Other fields of :class:`vlmagent.pretrain.critic.CriticConfig` for that critic."""
    then: list[dict[str, Any]] = field(default_factory=list)
    """Further stages, each continuing from the model the stage before left: a dict of the
    fields to change (:data:`vlmagent.pretrain.recipe.STAGE_FIELDS`; ``corpus_overrides``
    update the stage before's, field by field), with its own corpus (its ``seed``),
    optimizer and schedule: the same weights as ``init`` from the stage before's folder."""

    @classmethod
    def bundled(cls) -> PretrainConfig:
        """The bundled model's recipe: the defaults, then :data:`~vlmagent.pretrain.recipe.
        BUNDLED` (its later stage and critic). ``scripts/pretrain_tiny.py`` trains it."""
        return cls(**copy.deepcopy(BUNDLED))


def warmup_cosine(step: int, lr: float, warmup: int, steps: int) -> float:
    """Pretraining's learning rate at ``step``: linear warm-up to ``lr`` over ``warmup``
    steps, then cosine decay to 10% of it at ``steps``."""
    if step < warmup:
        return lr * (step + 1) / warmup
    frac = (step - warmup) / max(1, steps - warmup)
    return lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))


def _chat_texts(samples: Iterable[Any]) -> list[str]:
    # What the tokenizer will see: the Idefics v1 turn format around prompt and answer.
    return [f"User: {s.prompt}<end_of_utterance>\nAssistant: {s.answer}" for s in samples]


def build_processor_and_model(cfg: PretrainConfig, tokenizer_texts: list[str]) -> tuple[Any, Any]:
    """A fresh Idefics v1 model and its processor, with a BPE trained on ``tokenizer_texts``."""
    import torch

    from vlmagent.testing.tiny import TinySize, build_idefics, build_tokenizer, image_specials

    if cfg.gate_init not in ("ones", "zeros"):
        raise VlmAgentError(f"gate_init {cfg.gate_init!r}: choose ones or zeros")
    if not 1 <= cfg.cross_layer_interval <= cfg.layers:
        raise VlmAgentError(f"cross_layer_interval {cfg.cross_layer_interval}: "
                            f"between 1 and layers ({cfg.layers})")
    size = TinySize(hidden=cfg.hidden, layers=cfg.layers, heads=cfg.heads,
                    intermediate=cfg.intermediate, vocab_size=cfg.vocab_size)
    tok = build_tokenizer(cfg.vocab_size, image_specials("idefics"), seed=cfg.seed,
                          texts=tokenizer_texts, split=cfg.tokenizer_split,
                          min_frequency=cfg.tokenizer_min_frequency)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        model, processor = build_idefics(size, tok, cfg.image_size, cfg.patch_size,
                                         cfg.gate_init, cfg.cross_layer_interval)
    return processor, model


def load_processor_and_model(path: str | Path) -> tuple[Any, Any]:
    """An Idefics v1 model directory (e.g. an earlier stage), loaded for further training."""
    from transformers import AutoProcessor, IdeficsForVisionText2Text

    path = Path(path)
    if not (path / "config.json").is_file():
        raise VlmAgentError(f"--init {path}: not a model directory (no config.json)")
    processor = AutoProcessor.from_pretrained(path, local_files_only=True)
    model = IdeficsForVisionText2Text.from_pretrained(path, local_files_only=True)
    return processor, model


class _Batches:
    """The corpus as the scorer takes it: images shrunk to the model's size, and texts.

    Frames are rendered at ``render_size`` and shrunk here with the resampling the Idefics
    image processor uses (bicubic), so the processor's own resize is then the identity and
    the pixels are exactly those a ``render_size`` env frame gives at run time.
    """

    def __init__(self, samples: Iterable[Any], image_size: int) -> None:
        from PIL import Image

        self.prompts: list[str] = []
        self.answers: list[str] = []
        values = []
        images = []
        for s in samples:  # streamed: only the shrunk images are kept
            self.prompts.append(s.prompt)
            self.answers.append(s.answer)
            values.append(np.nan if getattr(s, "value", None) is None else s.value)
            images.append(np.asarray(
                Image.fromarray(s.image).resize((image_size, image_size), Image.BICUBIC)))
        self.images = np.stack(images)  # (N, S, S, 3) uint8
        self.values = np.asarray(values, dtype=np.float32)  # (N,), NaN: no value target

    def __len__(self) -> int:
        return len(self.prompts)


def make_scorers(model: Any, processor: Any) -> tuple[Any, Any]:
    """(scorer, action_scorer) that :func:`lm_loss` takes, both over ``model``.

    ``scorer`` scores a whole answer after the whole user turn; ``action_scorer`` uses the
    agent's own action template, so an action is scored exactly as the agent scores it.
    """
    from vlmagent.models.families import get_family
    from vlmagent.prompts import PromptBuilder
    from vlmagent.scoring import ActionScorer

    family = get_family("idefics")
    whole = PromptBuilder(processor, family, state_template="{}", action_template="{}")
    agents = PromptBuilder(processor, family, state_template="{}")
    return tuple(ActionScorer(model, processor, family, b, mode="prefix", action_norm="token")
                 for b in (whole, agents))


def lm_loss(
    scorer: Any,
    images: np.ndarray,
    prompts: list[str],
    answers: list[str],
    action_scorer: Any | None = None,
    value_head: Any | None = None,
    values: np.ndarray | None = None,
    value_coef: float = 1.0,
    parts: dict[str, float] | None = None,
    decision_weight: float = 0.0,
) -> Any:
    """Mean over samples of the answer's mean token NLL (the scorer does the forward),
    plus ``value_coef`` times the value head's mean squared error on the samples that have
    a value target (``values`` not NaN).

    With ``action_scorer`` (a scorer whose action template is the agent's), an ``action``
    sample's answer is split as the agent reads it: the template is context and only the
    action's own tokens are scored (Eq. 1's terms). Otherwise the ~15 template tokens,
    trivial to predict, would dilute the one decision that matters in the token mean. The
    value head reads the state prompt's last token of the same forward, as the agent's does.
    With ``decision_weight``, a ``generate`` sample adds that weight times its action's mean
    token NLL given the prompt and its reasoning (:func:`decision_encoding`), to the sum
    that is divided by the number of samples.
    ``parts``, when given, receives the two terms (``lm``, ``value``).
    """
    from vlmagent.pretrain.corpus import parse_action_answer
    from vlmagent.scoring import merge_encoded

    encs, decisions = [], []
    for i in range(len(prompts)):
        action = parse_action_answer(answers[i]) if action_scorer is not None else None
        if action is None:
            encs.append(scorer.encode(images[i:i + 1], [prompts[i]], [answers[i]]))
        else:
            encs.append(action_scorer.encode(images[i:i + 1], [prompts[i]], [action]))
        if decision_weight > 0 and action is None:
            enc = decision_encoding(scorer, images[i:i + 1], prompts[i], answers[i])
            if enc is not None:
                decisions.append(enc)
    n = len(encs)
    out = scorer.score_encoded(merge_encoded(encs + decisions))  # (B, 1), token-normalised
    ll = out.log_likelihoods.float()[:, 0]
    loss = -ll[:n].mean()
    if decisions:
        loss = loss - decision_weight * ll[n:].sum() / n
    if parts is not None:
        parts["lm"] = float(loss.detach())
    if value_head is not None and values is not None:
        import torch

        target = torch.as_tensor(values, dtype=torch.float32, device=out.value_hidden.device)
        keep = ~torch.isnan(target)
        if keep.any():
            mse = ((value_head(out.value_hidden[:n][keep]) - target[keep]) ** 2).mean()
            loss = loss + value_coef * mse
            if parts is not None:
                parts["value"] = float(mse.detach())
    return loss


def decision_encoding(scorer: Any, images: np.ndarray, prompt: str, answer: str) -> Any:
    """A ``generate`` sample's answer encoded as an action after its reasoning: the whole
    answer is the assistant text (the same tokens as ``scorer.encode`` of it), but only the
    action inside ``<answer>`` is scored; None for an answer of another format."""
    import re

    from vlmagent.answers import ANSWER_CLOSE, ANSWER_OPEN, THINK_CLOSE, THINK_OPEN
    from vlmagent.prompts import PromptBuilder
    from vlmagent.scoring import PromptEncoder

    m = re.fullmatch(rf"({re.escape(THINK_OPEN)}.*{re.escape(THINK_CLOSE + ANSWER_OPEN)})"
                     rf"(.+){re.escape(ANSWER_CLOSE)}", answer, re.S)
    if m is None:
        return None
    template = m.group(1).replace("{", "{{").replace("}", "}}") + "{}" + ANSWER_CLOSE
    builder = PromptBuilder(scorer.processor, scorer.family, state_template="{}",
                            action_template=template)
    encoder = PromptEncoder(scorer.processor, scorer.family, builder, scorer.cross_attention)
    return encoder.encode(images, [prompt], [m.group(2)])


def pretrain(
    cfg: PretrainConfig,
    out_dir: Path,
    *,
    log: Callable[[str], None] = print,
    resume_from: str | Path | None = None,
) -> dict[str, Any]:
    """Generate the corpus, train tokenizer and model, save a model directory to ``out_dir``;
    with ``cfg.then``, each further stage in turn on the same model. ``resume_from``: a model
    directory whose ``pretrain.json`` holds this recipe's first stages (its weights are what
    they leave: the same as training them again); only the stages after those are trained.

    Returns the training summary (also written to ``out_dir/pretrain.json``): the first
    stage's config, corpus and loss history, the totals of the timings, the last stage's
    final loss, and, for each stage after the first, ``stages``: its changes, corpus,
    timings, history and final loss.
    """
    from vlmagent.models.loading import quiet_libraries
    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus

    quiet_libraries()
    origin = provenance()  # the code that runs now (the checkout may change meanwhile)
    stages = stage_configs(cfg)
    corpora = [CorpusConfig(**s.corpus_overrides) for s in stages]  # all checked up front
    critic = critic_config(cfg)
    t0 = time.perf_counter()
    first, records, value_head = stages[0], [], None
    resumed = _resumed(resume_from, cfg, corpora)
    # Two passes over the same seeded stream: texts for the tokenizer, then the model inputs
    # (cheaper in memory than holding every full-size frame).
    if resumed:
        records = resumed["stages"]
        processor, model = load_processor_and_model(resume_from)
        value_head = _value_head(cfg, model, saved=Path(resume_from))
    elif first.init:
        processor, model = load_processor_and_model(first.init)
    else:
        texts = _chat_texts(iter_corpus(first.samples, first.seed, first.render_size,
                                        corpora[0]))
        processor, model = build_processor_and_model(first, texts)
    n_params = sum(p.numel() for p in model.parameters())
    for i, (stage, corpus_cfg) in enumerate(zip(stages, corpora, strict=True)):
        if i < len(records):
            continue  # resumed
        if len(stages) > 1:
            log(f"stage {i + 1}/{len(stages)}")
        record, value_head = _stage(stage, corpus_cfg, processor, model, value_head, log,
                                    t0 if i == 0 else time.perf_counter(), n_params)
        records.append(record)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(out_dir)
    processor.save_pretrained(out_dir)
    if value_head is not None:
        from safetensors.torch import save_file

        from vlmagent.agents.heads import VALUE_HEAD_FILE

        save_file({k: v.detach().contiguous() for k, v in value_head.state_dict().items()},
                  str(out_dir / VALUE_HEAD_FILE))
    summary = {
        "config": asdict(cfg),
        "corpus": records[0]["corpus"],
        "tokenizer": {"split": cfg.tokenizer_split, "vocab_size_cap": cfg.vocab_size,
                      "min_frequency": cfg.tokenizer_min_frequency,
                      "vocab_size": len(processor.tokenizer)},
        "provenance": origin,
        "parameters": n_params,
        "corpus_seconds": round(sum(r["corpus_seconds"] for r in records), 1),
        "train_seconds": round(sum(r["train_seconds"] for r in records), 1),
        "history": records[0]["history"],
        "final_loss": records[-1]["final_loss"],
    }
    if len(records) > 1:
        summary["stages"] = [{"changes": change, **record}
                             for change, record in zip(cfg.then, records[1:], strict=True)]
    if resumed:
        summary["resumed_from"] = resumed["from"]
    if critic is not None:
        from vlmagent.pretrain.critic import pretrain_critic

        summary["critic"] = pretrain_critic(out_dir, critic, corpora[-1], stages[-1].render_size,
                                            log)
    (out_dir / "pretrain.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _resumed(path: str | Path | None, cfg: PretrainConfig, corpora: list[Any]
             ) -> dict[str, Any] | None:
    """What ``resume_from`` holds of the recipe: its stage records, and where they came
    from (folder, number of stages, the provenance of the run that trained them)."""
    if path is None:
        return None
    record_path = Path(path) / "pretrain.json"
    if not record_path.is_file():
        raise VlmAgentError(f"--resume-from {path}: no pretrain.json (not a pretrained model)")
    record = json.loads(record_path.read_text())
    stages = resumed_stages(record, cfg, corpora, str(path))
    return {"stages": stages, "from": {"path": str(path), "stages": len(stages),
                                       "provenance": record.get("provenance")}}


def _stage(cfg: PretrainConfig, corpus_cfg: Any, processor: Any, model: Any, value_head: Any,
           log: Callable[[str], None], t0: float, n_params: int) -> tuple[dict[str, Any], Any]:
    """One stage's corpus and optimizer steps on ``model`` (in place); returns its record
    and the value head (``value_head`` carried on, or a new one when this stage is the
    first to have a value loss)."""
    import torch

    from vlmagent.pretrain.corpus import iter_corpus

    data = _Batches(iter_corpus(cfg.samples, cfg.seed, cfg.render_size, corpus_cfg),
                    int(model.config.vision_config.image_size))
    t_corpus = time.perf_counter() - t0
    log(f"corpus: {len(data)} samples, tokenizer: {len(processor.tokenizer)} tokens "
        f"({t_corpus:.0f}s)")
    scorer, action_scorer = make_scorers(model, processor)
    log(f"model: Idefics v1, {n_params:,} parameters")
    torch.manual_seed(cfg.seed)
    if value_head is None:
        value_head = _value_head(cfg, model)
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embed" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embed" not in n)]
    if value_head is not None:
        decay += [p for p in value_head.parameters() if p.ndim >= 2]
        no_decay += [p for p in value_head.parameters() if p.ndim < 2]
    opt = torch.optim.AdamW(
        [{"params": decay, "weight_decay": cfg.weight_decay},
         {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95),
    )

    def lr_at(step: int) -> float:
        return warmup_cosine(step, cfg.lr, cfg.warmup, cfg.steps)

    rng = np.random.default_rng(cfg.seed)
    model.train()
    t1 = time.perf_counter()
    with threads.adaptive():
        history = _train_steps(cfg, model, opt, lr_at, rng, data, scorer, action_scorer, log, t1,
                               value_head)
    model.eval()
    return {"corpus": asdict(corpus_cfg), "corpus_seconds": round(t_corpus, 1),
            "train_seconds": round(time.perf_counter() - t1, 1), "history": history,
            "final_loss": history[-1]["loss"] if history else None}, value_head


def _value_head(cfg: PretrainConfig, model: Any, saved: Path | None = None) -> Any:
    """The value head trained with the model (the agent's :class:`ValueHead`; an ``init``
    model's own when it ships one), or None with ``value_coef`` 0; ``saved``: the one that
    folder ships, or None."""
    from vlmagent.agents.heads import VALUE_HEAD_FILE, ValueHead

    folder = saved or (Path(cfg.init) if cfg.init else None)
    path = folder / VALUE_HEAD_FILE if folder is not None else None
    if (cfg.value_coef <= 0 and saved is None) or (saved and not path.is_file()):
        return None
    head = ValueHead(int(model.config.hidden_size))
    if path is not None and path.is_file():
        from safetensors.torch import load_file

        head.load_state_dict(load_file(str(path)))
    return head


def _train_steps(cfg: PretrainConfig, model: Any, opt: Any, lr_at: Callable[[int], float],
                 rng: np.random.Generator, data: _Batches, scorer: Any, action_scorer: Any,
                 log: Callable[[str], None], t1: float, value_head: Any = None
                 ) -> list[dict[str, Any]]:
    """The optimizer steps; returns the loss history."""
    import torch

    params = list(model.parameters()) + (list(value_head.parameters()) if value_head else [])
    history, window, value_window = [], [], []
    for step in range(cfg.steps):
        threads.adapt()
        idx = rng.integers(0, len(data), size=cfg.batch_size)
        for g in opt.param_groups:
            g["lr"] = lr_at(step)
        parts: dict[str, float] = {}
        loss = lm_loss(scorer, data.images[idx], [data.prompts[i] for i in idx],
                       [data.answers[i] for i in idx], action_scorer, value_head,
                       data.values[idx], cfg.value_coef, parts, cfg.decision_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        window.append(parts["lm"])
        if "value" in parts:
            value_window.append(parts["value"])
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            mean = float(np.mean(window))
            line = {"step": step + 1, "loss": mean, "lr": lr_at(step)}
            if value_window:
                line["value_mse"] = float(np.mean(value_window))
            history.append(line)
            rate = (step + 1) / (time.perf_counter() - t1)
            value = f", value MSE {line['value_mse']:.4f}" if value_window else ""
            log(f"step {step + 1}/{cfg.steps} loss {mean:.4f}{value} ({rate:.2f} steps/s)")
            window, value_window = [], []
    return history
