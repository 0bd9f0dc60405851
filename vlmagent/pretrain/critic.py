"""The critic shipped with a model: adapters of its own and a value head, trained on the corpus.

A critic that starts from scratch in every run reads nothing of the state for thousands
of updates (``bench/critic.py``: a value head on the model's frozen features explains
none of the return on the MiniGrid envs), so GAE's advantages are the episode's outcome
minus a constant. This trains, once with the model, what ``--critic adapter`` uses
(:mod:`vlmagent.agents.vlm`): LoRA adapters on the top ``layers`` decoder layers and the
value head on their state prompt's last token, by squared error to the value targets of
the corpus's ``action`` states (:func:`vlmagent.pretrain.corpus_config.value_target`:
discounted success at the oracle's distance), the same other gridworlds the model was
pretrained on, never a benchmark. It is written to ``MODEL/critic/``, where the agent
finds it.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.errors import VlmAgentError

#: The agent's action list while the critic trains: the value head reads the state
#: prompt's last token, before any action's text (causal attention), so one suffices.
CRITIC_ACTIONS = ("move forward",)


@dataclass
class CriticConfig:
    """How the shipped critic is trained."""

    samples: int = 20_000
    """Corpus samples drawn; their ``action`` states (about 64%) are the training set, a
    tenth of them held out for the log's R^2."""
    steps: int = 3_000
    """Adam steps."""
    batch_size: int = 32
    """States per step."""
    lr: float = 1e-3
    """Adam learning rate (constant)."""
    layers: int = 2
    """Decoder layers (from the top) that carry the critic's adapters."""
    lora_r: int = 64
    """Rank of the critic's adapters."""
    seed: int = 0
    """Seeds the corpus draw (offset from the model's), the value head and the batches."""
    log_every: int = 250
    """Steps between log lines."""
    corpus_overrides: dict[str, Any] = field(default_factory=dict)
    """Fields of :class:`~vlmagent.pretrain.corpus.CorpusConfig` to change, for the
    critic's states, from the corpus the model was pretrained on last (its mix of sources,
    say)."""


def corpus_states(samples: int, seed: int, corpus_cfg: Any, image_size: int, render_size: int
                  ) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(images (N, S, S, 3) uint8 shrunk to the model's input as pretraining does, the
    descriptions, the value targets) of the ``action`` samples among ``samples``."""
    from PIL import Image

    from vlmagent.pretrain.corpus import iter_corpus

    images, texts, values = [], [], []
    for s in iter_corpus(samples, seed, render_size, corpus_cfg):
        if s.task != "action" or s.value is None:
            continue
        image = Image.fromarray(s.image)
        if image.size != (image_size, image_size):
            image = image.resize((image_size, image_size), Image.BICUBIC)
        images.append(np.asarray(image))
        texts.append(s.description)
        values.append(s.value)
    if not values:
        raise VlmAgentError(f"no action states with a value target in {samples} corpus samples")
    return np.stack(images), texts, np.asarray(values, dtype=np.float32)


def pretrain_critic(model_dir: str | Path, cfg: CriticConfig, corpus_cfg: Any,
                    render_size: int = 224, log: Callable[[str], None] = print
                    ) -> dict[str, Any]:
    """Train the critic of the model in ``model_dir`` and write it to ``model_dir/critic/``
    (atomically: an earlier critic stays until the new one is complete). ``corpus_cfg``:
    the corpus the model was pretrained on last, ``cfg.corpus_overrides`` applied here.
    Returns the record pretrain.json keeps (config, corpus, states, timings, losses,
    held-out R^2)."""
    import dataclasses

    import torch

    from vlmagent.agents.config import VLMConfig
    from vlmagent.agents.vlm import VLMAgent
    from vlmagent.models.lora import CRITIC

    model_dir = Path(model_dir)
    corpus_cfg = dataclasses.replace(corpus_cfg, **cfg.corpus_overrides)
    t0 = time.perf_counter()
    # The adapters' random init is seeded here, so the critic is the recipe's whatever ran
    # before in the process (a one-command pretraining or a resumed one, the script alone).
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        agent = VLMAgent.from_config(
            VLMConfig(model=str(model_dir), critic="adapter", lora_layers=cfg.layers,
                      lora_r=cfg.lora_r, pretrained_value_head=False, device="cpu",
                      quantize="none", dtype="fp32"),
            CRITIC_ACTIONS, seed=cfg.seed)
    # Frames shrunk as pretraining's are (the processor's resize is then the identity);
    # a model without one input size (not Idefics v1) keeps the rendered frames.
    vision = getattr(agent.loaded.model.config, "vision_config", None)
    size = int(getattr(vision, "image_size", 0) or render_size)
    images, texts, y = corpus_states(cfg.samples, cfg.seed + 17, corpus_cfg, size, render_size)
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(y))
    held, fit = order[:len(y) // 10], order[len(y) // 10:]
    t_corpus = time.perf_counter() - t0
    log(f"critic: {len(fit)} corpus states to fit, {len(held)} held out ({t_corpus:.0f}s)")
    agent.encode_cache_size = 0  # each batch is new states: nothing to reuse
    params = agent.trainable_groups()["value"]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    target = torch.from_numpy(y)

    def batch(ii: np.ndarray) -> dict[str, Any]:
        return {"image": images[ii], "text": [texts[i] for i in ii]}

    def r2(ii: np.ndarray) -> float:
        agent.train(False)
        with torch.no_grad():
            p = torch.cat([agent.critic_values(batch(ii[j:j + 64]))
                           for j in range(0, len(ii), 64)]).double().numpy()
        agent.train(True)
        return 1.0 - float(((p - y[ii]) ** 2).mean() / max(float(y[ii].var()), 1e-12))

    history, window = [], []
    agent.train(True)
    t1 = time.perf_counter()
    with torch.enable_grad():
        for step in range(1, cfg.steps + 1):
            ii = rng.choice(fit, cfg.batch_size, replace=False)
            loss = ((agent.critic_values(batch(ii)) - target[ii]) ** 2).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            window.append(float(loss.detach()))
            if step % cfg.log_every == 0 or step == cfg.steps:
                line = {"step": step, "mse": float(np.mean(window))}
                history.append(line)
                log(f"critic step {step}/{cfg.steps} value MSE {line['mse']:.5f} "
                    f"({step / (time.perf_counter() - t1):.2f} steps/s)")
                window = []
    record = {"config": dataclasses.asdict(cfg), "corpus": dataclasses.asdict(corpus_cfg),
              "states": int(len(fit)),
              "held_out_states": int(len(held)), "held_out_r2": round(r2(held), 4),
              "corpus_seconds": round(t_corpus, 1),
              "train_seconds": round(time.perf_counter() - t1, 1), "history": history}
    log(f"critic: held-out corpus R^2 {record['held_out_r2']:+.3f}")
    with tempfile.TemporaryDirectory(dir=model_dir) as tmp:
        agent.save_weights(Path(tmp))
        new, old = Path(tmp) / CRITIC, model_dir / CRITIC
        if old.exists():
            old.replace(Path(tmp) / "previous")
        new.replace(old)
    return record
