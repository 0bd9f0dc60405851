"""Batches of real observations for tests, benchmarks and the GPU check."""

from __future__ import annotations

import contextlib
import io
from typing import Any

import numpy as np


def random_walk(env_name: str, n: int, seed: int = 0, **env_options: Any) -> dict[str, Any]:
    """``n`` observations of one random walk in ``env_name`` (reset with a fresh seed at
    each episode end), batched: ``{"image": (n, H, W, 3) uint8, "text": [str] * n}``.
    Consecutive states differ, as in a real minibatch."""
    from vlmagent.envs import make_env

    env = make_env(env_name, **env_options)
    rng = np.random.default_rng(seed)
    images, texts = [], []
    with contextlib.redirect_stdout(io.StringIO()):  # BabyAI prints rejection sampling
        obs, _ = env.reset(seed=seed)
        while len(texts) < n:
            images.append(obs["image"])
            texts.append(obs["text"])
            obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            if term or trunc:
                obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    env.close()
    return {"image": np.stack(images), "text": texts}
