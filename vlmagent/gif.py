"""An animated GIF of one episode: each frame beside the policy's action probabilities."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import evaluate

PANEL_WIDTH = 260
BAR_COLOR = (70, 130, 220)
CHOSEN_COLOR = (230, 120, 40)


def draw_frame(
    image: np.ndarray, names: list[str], probs: np.ndarray, chosen: int | None, caption: str
) -> Any:
    """The env frame with a panel of horizontal probability bars (the chosen one orange)."""
    from PIL import Image, ImageDraw

    h, w = image.shape[:2]
    height = max(h, 40 + 26 * len(names))
    canvas = Image.new("RGB", (w + PANEL_WIDTH, height), (255, 255, 255))
    canvas.paste(Image.fromarray(image), (0, 0))
    draw = ImageDraw.Draw(canvas)
    draw.text((w + 8, 6), caption, fill=(0, 0, 0))
    for i, (name, p) in enumerate(zip(names, probs, strict=True)):
        y = 28 + 26 * i
        draw.text((w + 8, y), f"{name} {p:.2f}", fill=(0, 0, 0))
        bar = int((PANEL_WIDTH - 16) * float(p))
        color = CHOSEN_COLOR if i == chosen else BAR_COLOR
        draw.rectangle([w + 8, y + 13, w + 8 + max(bar, 1), y + 20], fill=color)
    return canvas


def record_gif(
    agent: Any,
    env_name: str,
    path: Path,
    *,
    seed: int = 0,
    greedy: bool = False,
    env_options: dict[str, Any] | None = None,
    frame_ms: int = 400,
) -> int:
    """Play the first evaluation episode of ``seed`` and write it to ``path``; returns steps.

    The episode is recorded by :func:`vlmagent.evaluate.evaluate` (same seed, same
    Generator), so the GIF shows episode 0 of ``vlmagent eval --seed S``.
    """
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise VlmAgentError(f"--gif needs a .gif file name, not {path.name!r}")
    stats = evaluate(agent, env_name, episodes=1, seed=seed, greedy=greedy,
                     env_options=env_options, num_envs=1, record=1)
    episode = stats.records[0]
    names = list(agent.action_names)
    frames, total = [], 0.0
    for t, step in enumerate(episode.steps):
        # A generating policy has no probabilities: its bar is the action it took.
        probs = step.probs if step.probs is not None else np.eye(len(names))[step.action]
        said = "" if step.answer in (None, "valid") else f"  invalid ({step.answer})"
        frames.append(draw_frame(step.image, names, probs, step.action,
                                 f"step {t}  return {total:.2f}{said}"))
        total += step.reward
    frames.append(
        draw_frame(
            episode.final_image,
            names,
            np.zeros(len(names)),
            None,
            f"end: step {episode.length}  return {total:.2f}",
        )
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    frames[0].save(
        tmp, format="GIF", save_all=True, append_images=frames[1:], duration=frame_ms, loop=0
    )
    tmp.replace(path)
    return episode.length
