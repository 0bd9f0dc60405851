"""What `vlmagent describe` does: reset an env, take random actions, record each step."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def describe_steps(
    env_name: str, *, seed: int = 0, steps: int = 0, out: Path | None = None, **env_options: Any
) -> list[dict[str, Any]]:
    """Reset ``env_name`` with ``seed`` and take ``steps`` uniformly random actions.

    Returns one record per observation (the reset, then each step) with the keys
    ``env, seed, step, action, reward, terminated, truncated, text, actions, image``.
    ``image`` is the path of a PNG written into ``out``, or None when ``out`` is None.
    When an episode ends, the env is reset with the next seed and the walk goes on.
    """
    from vlmagent.envs import make_env

    env = make_env(env_name, **env_options)
    names = list(env.get_wrapper_attr("action_names"))
    rng = np.random.default_rng(seed)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    episode_seed = seed
    obs, _ = env.reset(seed=episode_seed)
    records = [_record(env_name, episode_seed, 0, None, 0.0, False, False, obs, names, out)]
    for t in range(1, steps + 1):
        a = int(rng.integers(len(names)))
        obs, reward, terminated, truncated, _ = env.step(a)
        records.append(
            _record(
                env_name,
                episode_seed,
                t,
                names[a],
                float(reward),
                terminated,
                truncated,
                obs,
                names,
                out,
            )
        )
        if (terminated or truncated) and t < steps:
            episode_seed += 1
            obs, _ = env.reset(seed=episode_seed)
            records.append(
                _record(
                    env_name, episode_seed, t, None, 0.0, False, False, obs, names, out, tag="reset"
                )
            )
    env.close()
    return records


def _record(
    env_name: str,
    seed: int,
    step: int,
    action: str | None,
    reward: float,
    terminated: bool,
    truncated: bool,
    obs: dict[str, Any],
    names: list[str],
    out: Path | None,
    tag: str = "",
) -> dict[str, Any]:
    image = None
    if out is not None:
        from PIL import Image

        path = out / f"seed{seed}-step{step:04d}{'-' + tag if tag else ''}.png"
        Image.fromarray(obs["image"]).save(path)
        image = str(path)
    return {
        "env": env_name,
        "seed": seed,
        "step": step,
        "action": action,
        "reward": reward,
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "text": obs["text"],
        "actions": names,
        "image": image,
    }
