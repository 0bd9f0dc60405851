"""The episode viewer's content, one piece per recorded step: the observation (and the
image as the model received it), the description, the prompt, the policy's output, and
what followed, then the episode's final observation.

Every piece is static HTML whose numbers are machine-readable as well as shown: each
action row carries ``data-prob`` (and ``data-score``) at full precision (``repr``), each
step ``data-value``, ``data-reward``, ``data-terminated`` and ``data-truncated``; the
shown numbers are rounded. Images are inline PNG data URIs (:func:`png_data_uri`),
palette images when a frame has at most 256 colours, as every gridworld frame has.
"""

from __future__ import annotations

import base64
import io
import os
from collections.abc import Sequence

import numpy as np

from vlmagent.evaluate import EpisodeRecord, StepRecord
from vlmagent.viewer_page import esc

#: CSS pixels an image is shown at (small ones enlarged, pixelated).
DISPLAY_PX = 224


def png_bytes(image: np.ndarray) -> bytes:
    """A uint8 (h, w, 3) image as PNG, lossless. An image of at most 256 colours (every
    gridworld frame: 20-120) is stored as an exact palette image, half the size of RGB."""
    from PIL import Image

    rgb = np.ascontiguousarray(image, dtype=np.uint8)
    packed = (rgb[..., 0].astype(np.uint32) << 16) | (rgb[..., 1].astype(np.uint32) << 8) \
        | rgb[..., 2]
    colours, index = np.unique(packed.ravel(), return_inverse=True)
    if len(colours) <= 256:
        im = Image.fromarray(index.reshape(packed.shape).astype(np.uint8), mode="P")
        palette = np.stack([colours >> 16, (colours >> 8) & 255, colours & 255], axis=1)
        im.putpalette(palette.astype(np.uint8).ravel().tolist())
    else:
        im = Image.fromarray(rgb)
    buf = io.BytesIO()
    im.save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def png_data_uri(image: np.ndarray) -> str:
    """A uint8 (h, w, 3) image as a ``data:image/png;base64,...`` URI (see :func:`png_bytes`)."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(image)).decode("ascii")


def _img(image: np.ndarray, cls: str, alt: str) -> str:
    h, w = image.shape[:2]
    scale = DISPLAY_PX / max(h, w)
    return (f'<img class="{cls}" alt="{esc(alt)}" width="{round(w * scale)}" '
            f'height="{round(h * scale)}" src="{png_data_uri(image)}">')


def _figure(image: np.ndarray, cls: str, caption: str) -> str:
    h, w = image.shape[:2]
    return (f'<figure>{_img(image, cls, caption)}<figcaption>{esc(caption)}, '
            f'{w}&times;{h}</figcaption></figure>')


def _flag(value: bool) -> str:
    return "yes" if value else "no"


def _prompt_block(step: StepRecord) -> str:
    """The state prompt and the model's exact input text (shared part once, then each
    action's continuation), or a note that the agent reads no text."""
    if step.state_prompt is None:
        return ('<p class="no-prompt">This agent reads no text: the description is shown '
                'for reference only.</p>')
    out = f'<h4>State prompt</h4><pre class="state-prompt">{esc(step.state_prompt)}</pre>'
    if step.model_prompts and len(step.model_prompts) == 1:  # a generating policy's prompt
        out += ('<details class="model-text"><summary>Model input text, exactly as '
                'tokenized (the model writes after it)</summary>'
                f'<pre class="shared">{esc(step.model_prompts[0])}</pre></details>')
    elif step.model_prompts:
        shared = os.path.commonprefix(step.model_prompts)
        items = "".join(f"<li><pre>{esc(p[len(shared):])}</pre></li>"
                        for p in step.model_prompts)
        out += (f'<details class="model-text"><summary>Model input text, exactly as '
                f'tokenized ({len(step.model_prompts)} prompts: the shared part, then each '
                f'action\'s end)</summary><pre class="shared">{esc(shared)}</pre>'
                f'<ol class="continuations">{items}</ol></details>')
    return out


def _written(step: StepRecord, names: Sequence[str]) -> str:
    """A generating policy's step: the text it wrote, the action read from it, and whether
    it was valid (an invalid step took the fallback action)."""
    valid = step.answer == "valid"
    verdict = (f"valid: {names[step.action]}" if valid
               else f"invalid ({step.answer}): the fallback action {names[step.action]}")
    return (f'<pre class="generated">{esc(step.generated or "")}</pre>'
            f'<p class="answer {"valid" if valid else "invalid"}" '
            f'data-valid="{int(valid)}">{esc(verdict)}</p>')


def _distribution(step: StepRecord, names: Sequence[str], score_name: str | None) -> str:
    head = '<th>action</th><th colspan="2">probability</th>'
    if step.scores is not None:
        head += f'<th class="score">{esc(score_name or "score")}</th>'
    rows = []
    for i, (name, p) in enumerate(zip(names, step.probs, strict=True)):
        chosen = i == step.action
        score_attr = score_cell = ""
        if step.scores is not None:
            score_attr = f' data-score="{float(step.scores[i])!r}"'
            score_cell = f'<td class="score">{float(step.scores[i]):.3f}</td>'
        mark = ' <span class="mark">&#9664; chosen</span>' if chosen else ""
        rows.append(
            f'<tr class="action{" chosen" if chosen else ""}" data-index="{i}" '
            f'data-prob="{float(p)!r}"{score_attr}><th scope="row">{esc(name)}{mark}</th>'
            f'<td class="bar"><span style="width:{100 * float(p):.2f}%"></span></td>'
            f'<td class="p">{float(p):.3f}</td>{score_cell}</tr>'
        )
    return (f'<table class="dist"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(rows)}</tbody></table>')


def _policy_block(step: StepRecord, names: Sequence[str], score_name: str | None) -> str:
    if step.probs is None:  # a generating policy: no distribution over the actions
        return f"<h4>Written output</h4>{_written(step, names)}"
    return f"<h4>Action distribution</h4>{_distribution(step, names, score_name)}"


def step_html(episode: int, t: int, step: StepRecord, names: Sequence[str],
              score_name: str | None, so_far: float, n: int) -> str:
    """Step ``t`` of ``n`` of episode ``episode`` as one ``<article>``; ``so_far`` is the
    return before this step's reward."""
    value = "" if step.value is None else f' data-value="{step.value!r}"'
    images = _figure(step.image, "obs", "observation")
    if step.model_image is not None:
        images += _figure(step.model_image, "model-input", "as the model received it")
    outcome = [("V(s)", "value", "n/a (no value estimate)" if step.value is None
                else f"{step.value:.4f}"),
               ("reward", "reward", f"{step.reward:g}"),
               ("return so far", "so-far", f"{so_far + step.reward:g}"),
               ("terminated", "terminated", _flag(step.terminated)),
               ("truncated", "truncated", _flag(step.truncated))]
    dl = "".join(f'<dt>{esc(k)}</dt><dd class="{c}">{esc(v)}</dd>' for k, c, v in outcome)
    return (
        f'<article class="step" id="e{episode}-s{t}" data-episode="{episode}" data-step="{t}" '
        f'data-action="{step.action}" data-reward="{step.reward!r}" '
        f'data-terminated="{int(step.terminated)}" data-truncated="{int(step.truncated)}"'
        f'{value}><h3>Episode {episode + 1}, step {t + 1} of {n}: '
        f'<span class="taken">{esc(names[step.action])}</span></h3><div class="cols">'
        f'<div class="images">{images}</div>'
        f'<div class="texts"><h4>Description</h4><pre class="description">{esc(step.text)}</pre>'
        f"{_prompt_block(step)}</div>"
        f'<div class="policy">{_policy_block(step, names, score_name)}'
        f'<dl class="outcome">{dl}</dl></div></div></article>'
    )


def final_html(episode: int, record: EpisodeRecord) -> str:
    """The episode's last ``<article>``: its final observation, which no policy acted on."""
    last = record.steps[-1] if record.steps else None
    end = ("terminated" if last and last.terminated else
           "truncated (time limit)" if last and last.truncated else "ended")
    return (
        f'<article class="step final" id="e{episode}-end" data-episode="{episode}" '
        f'data-step="{record.length}"><h3>Episode {episode + 1}: {esc(end)} after '
        f"{record.length} steps, return {record.ret:g}</h3><div class=\"cols\">"
        f'<div class="images">{_figure(record.final_image, "obs", "final observation")}</div>'
        f'<div class="texts"><h4>Description</h4>'
        f'<pre class="description">{esc(record.final_text)}</pre>'
        f'<p class="no-prompt">The final observation: the policy does not act on it.</p>'
        f"</div></div></article>"
    )


def episode_summary(record: EpisodeRecord) -> str:
    """An episode's one-line summary (seed, return, length, outcome), as HTML."""
    return (f"env seed {record.seed} &middot; return {record.ret:g} &middot; "
            f"{record.length} steps &middot; {'success' if record.success else 'failure'}")
