"""Is a binding learnable at the bundled model's size? A text-only Llama on one corpus task.

Separates "the task is hard for a model this small" from "something in the Idefics path
(the image, the cross-attention, the corpus mix) is in the way": a plain
``LlamaForCausalLM`` of the bundled model's width and depth, trained from scratch on the
text of ONE corpus task with the bundled tokenizer, the pretraining optimizer and schedule
(AdamW 0.9/0.95, linear warm-up, cosine to 10%, clip 1.0) and its loss (the answer's mean
token NLL; for ``pickup`` only the action's tokens, the action template being context, as
the agent scores actions), and probed on held-out corpus scenes every ``--eval-every``
steps:

- ``--task pickup``: action samples of the corpus's pickup scenes (``BabyAI-PickupDist``,
  ``PickupLoc``), the agent often put in front of an object. Probe: P(pick up) (softmax
  over the five macro actions' summed log-probabilities) facing the asked-for object and
  facing another one, 300 held-out states. This is Fetch's decision (issue 30).
- ``--task lookup``: "Where is the red key?" on GoToLocal/PickupDist scenes. Probe: every
  place the description lists is a candidate answer; right when the true one scores
  highest (``bench/binding.py``'s lookup, on text). ``--format line`` asks for the
  description's own line instead ("a red key 3 steps ahead of me."), so the place follows
  the object's name as in the list (a plain induction copy).

    python bench/textonly.py --task pickup --steps 4000
    python bench/textonly.py --task lookup --steps 6000 --format line
    python bench/textonly.py --task share --samples 1500 --seed 7 [--corpus JSON]

``--task share`` trains nothing: it prints how often a corpus mix (the default, or
``--corpus``) poses the pickup decision, the share of its samples that are an ``action``
sample of a pickup scene facing an object.

Prints one line per probe and writes the history with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from binding import _facing_object  # noqa: E402  (bench/ is on sys.path as a script)

ACTIONS = ("move forward", "pick up", "move left", "move right", "move back")
PICKUP_SOURCES = {"BabyAI-PickupDist-v0": 1.0, "BabyAI-PickupLoc-v0": 1.0}
LOOKUP_SOURCES = {"BabyAI-GoToLocal-v0": 1.0, "BabyAI-PickupDist-v0": 1.0}
HELD_OUT_SEED = 424242  # the corpus seed bench/binding.py probes on; training uses 1000 + --seed


class Encoder:
    """Token ids of a (context, scored continuation) pair in the Idefics v1 turn format."""

    def __init__(self, tok) -> None:
        self.tok = tok

    def ids(self, text: str) -> list[int]:
        return self.tok(text, add_special_tokens=False).input_ids

    def pair(self, prompt: str, lead: str, scored: str) -> tuple[list[int], list[int]]:
        return (self.ids(f"User: {prompt}<end_of_utterance>\nAssistant:{lead}"),
                self.ids(scored))


def pickup_data(enc: Encoder, n: int, seed: int, facing: float, facing_target: float):
    """(train pairs, held-out probes): probes are (kind, five action pairs)."""
    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus
    from vlmagent.pretrain.scene_text import parse_action_answer
    from vlmagent.prompts import DEFAULT_ACTION_TEMPLATE

    lead = " " + DEFAULT_ACTION_TEMPLATE.split("{}")[0].rstrip()
    cfg = CorpusConfig(source_weights=PICKUP_SOURCES, task_weights={"action": 1.0},
                       facing_prob=facing, facing_target_prob=facing_target)
    train = [enc.pair(s.prompt, lead, " " + parse_action_answer(s.answer))
             for s in iter_corpus(n, 1000 + seed, image_size=32, config=cfg)]
    probe_cfg = CorpusConfig(source_weights=PICKUP_SOURCES, task_weights={"action": 1.0},
                             facing_prob=0.6, facing_target_prob=0.3)
    probes = []
    for s in iter_corpus(3000, HELD_OUT_SEED, image_size=32, config=probe_cfg):
        if not _facing_object(s.description):
            continue
        kind = "target" if "pick up" in s.best_actions else "wrong"
        probes.append((kind, [enc.pair(s.prompt, lead, " " + a) for a in ACTIONS]))
        if len(probes) == 300:
            break
    return train, probes


def lookup_data(enc: Encoder, n: int, seed: int, fmt: str):
    """(train pairs, held-out probes): probes are (index of the right one, candidate pairs)."""
    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus
    from vlmagent.pretrain.scene_text import cap, seen_things

    cfg = CorpusConfig(source_weights=LOOKUP_SOURCES, task_weights={"spatial": 1.0},
                       text_prob=1.0)

    def questions(count: int, corpus_seed: int):
        out = []
        for s in iter_corpus(count * 6, corpus_seed, image_size=32, config=cfg):
            q = re.search(r"\nWhere is the (.+)\?$", s.prompt)
            if q is None or s.answer.startswith("I don't see"):
                continue
            things = seen_things(s.description)
            places = list(dict.fromkeys(w for _, w in things))
            right = next(w for t, w in things if t.split(" ", 1)[1] == q.group(1))
            if fmt == "line":
                name = next(t for t, _ in things if t.split(" ", 1)[1] == q.group(1))
                answers = [f" {name} {w}." for w in places]
            else:
                answers = [f" {cap('the ' + q.group(1))} is {w}." for w in places]
            out.append((s.prompt, answers, places.index(right)))
            if len(out) == count:
                break
        return out

    train = [enc.pair(p, "", answers[right]) for p, answers, right in questions(n, 1000 + seed)]
    probes = [(right, [enc.pair(p, "", a) for a in answers])
              for p, answers, right in questions(300, HELD_OUT_SEED) if len(answers) >= 2]
    return train, probes


def decision_share(overrides: dict, samples: int, seed: int) -> dict[str, float]:
    """How often a corpus mix poses Fetch's decision: the share of its samples that are an
    ``action`` sample of a pickup scene with an object 1 step ahead (and, of those, the
    share where the object is the asked-for one)."""
    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus

    decisions = targets = 0
    for s in iter_corpus(samples, seed, image_size=32, config=CorpusConfig(**overrides)):
        if s.task == "action" and s.source in PICKUP_SOURCES and _facing_object(s.description):
            decisions += 1
            targets += "pick up" in s.best_actions
    return {"samples": samples, "decision_share": decisions / samples,
            "asked_for_share": targets / max(decisions, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", choices=("pickup", "lookup", "share"), required=True,
                    help="share: no training, how often the --corpus mix poses the decision")
    ap.add_argument("--corpus", default="{}", metavar="JSON",
                    help="share: CorpusConfig fields to change (as scripts/pretrain_tiny.py)")
    ap.add_argument("--format", choices=("is", "line"), default="is",
                    help="lookup answers: the corpus's 'The red key is ...' or the list's line")
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--samples", type=int, default=20000, help="training questions")
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--hidden", type=int, default=64)
    ap.add_argument("--layers", type=int, default=4)
    ap.add_argument("--heads", type=int, default=4)
    ap.add_argument("--facing", type=float, default=0.5, help="pickup: CorpusConfig.facing_prob")
    ap.add_argument("--facing-target", type=float, default=0.3,
                    help="pickup: CorpusConfig.facing_target_prob")
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tokenizer", default="tiny",
                    help="a model directory (default: the bundled model)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="JSON of the probe history")
    args = ap.parse_args()
    if args.task == "share":
        from vlmagent.errors import VlmAgentError
        from vlmagent.pretrain.recipe import corpus_option

        try:
            corpus = corpus_option(args.corpus)
        except VlmAgentError as err:
            raise SystemExit(str(err)) from None
        print(json.dumps(decision_share(corpus, args.samples, args.seed)))
        return
    if args.steps < 1 or args.samples < args.batch_size or args.eval_every < 1:
        raise SystemExit("textonly: need --steps >= 1, --samples >= --batch-size, "
                         "--eval-every >= 1")

    import torch
    from transformers import AutoTokenizer, LlamaConfig, LlamaForCausalLM

    from vlmagent.models.loading import resolve_model_path
    from vlmagent.pretrain.train import warmup_cosine

    torch.set_num_threads(args.threads)
    tok = AutoTokenizer.from_pretrained(resolve_model_path(args.tokenizer), local_files_only=True)
    enc = Encoder(tok)
    t0 = time.perf_counter()
    if args.task == "pickup":
        train, probes = pickup_data(enc, args.samples, args.seed, args.facing,
                                    args.facing_target)
    else:
        train, probes = lookup_data(enc, args.samples, args.seed, args.format)
    print(f"{len(train)} training questions, {len(probes)} held-out probes "
          f"({time.perf_counter() - t0:.0f}s)", flush=True)

    torch.manual_seed(args.seed)
    model = LlamaForCausalLM(LlamaConfig(
        vocab_size=len(tok), hidden_size=args.hidden, intermediate_size=4 * args.hidden,
        num_hidden_layers=args.layers, num_attention_heads=args.heads,
        max_position_embeddings=2048, tie_word_embeddings=False))
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "embed" not in n]
    rest = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "embed" not in n)]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.01},
                             {"params": rest, "weight_decay": 0.0}], lr=args.lr,
                            betas=(0.9, 0.95))
    pad = tok.pad_token_id or 0

    def scored(pairs):
        """Per pair: (summed log-prob of the continuation, its token count)."""
        width = max(len(c) + len(s) for c, s in pairs)
        ids = torch.full((len(pairs), width), pad)
        mask = torch.zeros((len(pairs), width), dtype=torch.long)
        target = torch.full((len(pairs), width), -100)
        for i, (c, s) in enumerate(pairs):
            ids[i, :len(c) + len(s)] = torch.tensor(c + s)
            mask[i, :len(c) + len(s)] = 1
            target[i, len(c):len(c) + len(s)] = torch.tensor(s)
        logp = model(input_ids=ids, attention_mask=mask).logits[:, :-1].log_softmax(-1)
        target = target[:, 1:]
        keep = (target != -100).float()
        ll = logp.gather(-1, target.clamp(min=0)[..., None])[..., 0]
        return (ll * keep).sum(1), keep.sum(1)

    def probe() -> dict[str, float]:
        model.eval()
        with torch.no_grad():
            if args.task == "pickup":
                by = {"target": [], "wrong": []}
                for kind, pairs in probes:
                    by[kind].append(float(scored(pairs)[0].softmax(0)[1]))
                out = {f"p_pickup_{k}": float(np.mean(v)) for k, v in by.items()}
            else:
                hits = [int(scored(pairs)[0].argmax()) == right for right, pairs in probes]
                out = {"lookup": float(np.mean(hits))}
        model.train()
        return out

    chance = ({} if args.task == "pickup" else
              {"chance": float(np.mean([1 / len(p) for _, p in probes]))})

    rng = np.random.default_rng(args.seed)
    history, window, t1 = [], [], time.perf_counter()
    for step in range(args.steps):
        for g in opt.param_groups:
            g["lr"] = warmup_cosine(step, args.lr, args.warmup, args.steps)
        total, count = scored([train[i] for i in rng.integers(0, len(train), args.batch_size)])
        loss = (-total / count).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        window.append(float(loss.detach()))
        if (step + 1) % args.eval_every == 0 or step + 1 == args.steps:
            row = {"step": step + 1, "loss": float(np.mean(window)), **probe(), **chance}
            history.append(row)
            rate = (step + 1) / (time.perf_counter() - t1)
            print(" ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                           for k, v in row.items()) + f" ({rate:.2f} steps/s)", flush=True)
            window = []
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                        "history": history}, indent=1) + "\n")


if __name__ == "__main__":
    main()
