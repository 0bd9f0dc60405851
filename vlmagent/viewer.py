"""Self-contained HTML pages: recorded episodes step by step, and compare's report.

``eval``/``zeroshot``/``train --html`` write :func:`episode_report_html` of the episodes
:func:`vlmagent.evaluate.evaluate` recorded (``record=N``); ``compare --html`` writes
:func:`compare_report_html`. A page is ONE file that works opened from disk: images are
inline PNG data URIs, the style and a small script are inline, nothing is fetched.

Every step is static HTML (the script only shows one at a time and moves between them),
so the page reads without JavaScript too, and its numbers are machine-readable: each
action row carries ``data-prob`` (and ``data-score``) at full precision, each step
``data-value``, ``data-reward``, ``data-terminated`` and ``data-truncated``. Every piece
of text goes through :func:`html.escape`.
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import EpisodeRecord, StepRecord

#: CSS pixels an image is shown at (small ones enlarged, pixelated).
DISPLAY_PX = 224
HTML_SUFFIXES = (".html", ".htm")


def check_html_path(path: Path | str, option: str = "--html") -> Path:
    """``path`` if a page can be written there, else a :class:`VlmAgentError` saying why.

    Checked before any work is done, so a typo does not cost an evaluation.
    """
    path = Path(path)
    if path.is_dir():
        raise VlmAgentError(f"{option} {path} is a directory; give a file name such as "
                            f"{path / 'report.html'}")
    if path.suffix.lower() not in HTML_SUFFIXES:
        raise VlmAgentError(f"{option} needs an .html file name, not {path.name!r}")
    parent = path.parent
    if not parent.is_dir():
        why = "is a file, not a folder" if parent.exists() else "does not exist"
        raise VlmAgentError(f"{option} {path}: folder {parent} {why}")
    if not os.access(parent, os.W_OK):
        raise VlmAgentError(f"{option} {path}: folder {parent} is not writable")
    return path


def write_page(path: Path | str, page: str, option: str = "--html") -> int:
    """Write ``page`` atomically to ``path`` (checked first); returns its size in bytes."""
    from vlmagent.fileio import write_text_atomic

    path = check_html_path(path, option)
    write_text_atomic(path, page)
    return path.stat().st_size


# ---------------------------------------------------------------- pieces


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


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
    return (f'<img class="{cls}" alt="{_e(alt)}" width="{round(w * scale)}" '
            f'height="{round(h * scale)}" src="{png_data_uri(image)}">')


def _figure(image: np.ndarray, cls: str, caption: str) -> str:
    h, w = image.shape[:2]
    return (f'<figure>{_img(image, cls, caption)}<figcaption>{_e(caption)}, '
            f'{w}&times;{h}</figcaption></figure>')


def _flag(value: bool) -> str:
    return "yes" if value else "no"


def _meta_table(meta: Mapping[str, Any]) -> str:
    items = "".join(f"<div><dt>{_e(k)}</dt><dd>{_e(v)}</dd></div>" for k, v in meta.items()
                    if v is not None)
    return f'<dl class="meta">{items}</dl>' if items else ""


def _prompt_block(step: StepRecord) -> str:
    """The state prompt and the model's exact input text (shared part once, then each
    action's continuation), or a note that the agent reads no text."""
    if step.state_prompt is None:
        return ('<p class="no-prompt">This agent reads no text: the description is shown '
                'for reference only.</p>')
    out = f'<h4>State prompt</h4><pre class="state-prompt">{_e(step.state_prompt)}</pre>'
    if step.model_prompts and len(step.model_prompts) == 1:  # a generating policy's prompt
        out += ('<details class="model-text"><summary>Model input text, exactly as '
                'tokenized (the model writes after it)</summary>'
                f'<pre class="shared">{_e(step.model_prompts[0])}</pre></details>')
    elif step.model_prompts:
        shared = os.path.commonprefix(step.model_prompts)
        items = "".join(f"<li><pre>{_e(p[len(shared):])}</pre></li>"
                        for p in step.model_prompts)
        out += (f'<details class="model-text"><summary>Model input text, exactly as '
                f'tokenized ({len(step.model_prompts)} prompts: the shared part, then each '
                f'action\'s end)</summary><pre class="shared">{_e(shared)}</pre>'
                f'<ol class="continuations">{items}</ol></details>')
    return out


def _written(step: StepRecord, names: Sequence[str]) -> str:
    """A generating policy's step: the text it wrote, the action read from it, and whether
    it was valid (an invalid step took the fallback action)."""
    valid = step.answer == "valid"
    verdict = (f"valid: {names[step.action]}" if valid
               else f"invalid ({step.answer}): the fallback action {names[step.action]}")
    return (f'<pre class="generated">{_e(step.generated or "")}</pre>'
            f'<p class="answer {"valid" if valid else "invalid"}" '
            f'data-valid="{int(valid)}">{_e(verdict)}</p>')


def _distribution(step: StepRecord, names: Sequence[str], score_name: str | None) -> str:
    head = '<th>action</th><th colspan="2">probability</th>'
    if step.scores is not None:
        head += f'<th class="score">{_e(score_name or "score")}</th>'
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
            f'data-prob="{float(p)!r}"{score_attr}><th scope="row">{_e(name)}{mark}</th>'
            f'<td class="bar"><span style="width:{100 * float(p):.2f}%"></span></td>'
            f'<td class="p">{float(p):.3f}</td>{score_cell}</tr>'
        )
    return (f'<table class="dist"><thead><tr>{head}</tr></thead>'
            f'<tbody>{"".join(rows)}</tbody></table>')


def _policy_block(step: StepRecord, names: Sequence[str], score_name: str | None) -> str:
    if step.probs is None:  # a generating policy: no distribution over the actions
        return f"<h4>Written output</h4>{_written(step, names)}"
    return f"<h4>Action distribution</h4>{_distribution(step, names, score_name)}"


def _step_html(episode: int, t: int, step: StepRecord, names: Sequence[str],
               score_name: str | None, so_far: float, n: int) -> str:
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
    dl = "".join(f'<dt>{_e(k)}</dt><dd class="{c}">{_e(v)}</dd>' for k, c, v in outcome)
    return (
        f'<article class="step" id="e{episode}-s{t}" data-episode="{episode}" data-step="{t}" '
        f'data-action="{step.action}" data-reward="{step.reward!r}" '
        f'data-terminated="{int(step.terminated)}" data-truncated="{int(step.truncated)}"'
        f'{value}><h3>Episode {episode + 1}, step {t + 1} of {n}: '
        f'<span class="taken">{_e(names[step.action])}</span></h3><div class="cols">'
        f'<div class="images">{images}</div>'
        f'<div class="texts"><h4>Description</h4><pre class="description">{_e(step.text)}</pre>'
        f"{_prompt_block(step)}</div>"
        f'<div class="policy">{_policy_block(step, names, score_name)}'
        f'<dl class="outcome">{dl}</dl></div></div></article>'
    )


def _final_html(episode: int, record: EpisodeRecord) -> str:
    last = record.steps[-1] if record.steps else None
    end = ("terminated" if last and last.terminated else
           "truncated (time limit)" if last and last.truncated else "ended")
    return (
        f'<article class="step final" id="e{episode}-end" data-episode="{episode}" '
        f'data-step="{record.length}"><h3>Episode {episode + 1}: {_e(end)} after '
        f"{record.length} steps, return {record.ret:g}</h3><div class=\"cols\">"
        f'<div class="images">{_figure(record.final_image, "obs", "final observation")}</div>'
        f'<div class="texts"><h4>Description</h4>'
        f'<pre class="description">{_e(record.final_text)}</pre>'
        f'<p class="no-prompt">The final observation: the policy does not act on it.</p>'
        f"</div></div></article>"
    )


def _episode_summary(record: EpisodeRecord) -> str:
    return (f"env seed {record.seed} &middot; return {record.ret:g} &middot; "
            f"{record.length} steps &middot; {'success' if record.success else 'failure'}")


# ---------------------------------------------------------------- pages

_STYLE = """
body{font:14px/1.4 system-ui,sans-serif;margin:0 1.2em 2em;color:#1d1d1f;background:#fff}
h1{font-size:1.3em;margin:.6em 0 .3em}h2{font-size:1.1em;margin:.4em 0}
h3{font-size:1em;margin:.5em 0}h4{margin:.6em 0 .2em;font-size:.9em;color:#555}
table{border-collapse:collapse}td,th{padding:2px 8px;text-align:left;vertical-align:top}
dl.meta{display:flex;flex-wrap:wrap;gap:2px 18px;margin:0 0 8px}dl.meta div{display:flex;gap:6px}
dl.meta dt{color:#666}dl.meta dd{margin:0}
table.grid td,table.grid th{border:1px solid #ddd}
#episodes tr.current{background:#fff3d6}#episodes button{font:inherit}
nav.controls{position:sticky;top:0;background:#f4f4f6;padding:6px 8px;margin:8px 0;
 border-radius:6px;display:flex;gap:6px;align-items:center;flex-wrap:wrap;z-index:1}
nav.controls button{font:inherit;padding:2px 10px}
#position{font-weight:600;min-width:15em;text-align:center}.keys{color:#666;font-size:.85em}
section.episode>.summary{display:none}section.episode.current>.summary{display:block}
article.step{display:none}article.step.current{display:block}
.cols{display:grid;grid-template-columns:auto minmax(16em,1fr) minmax(24em,32em);gap:16px}
.images{display:flex;flex-direction:column;gap:8px}figure{margin:0}
figcaption{font-size:.8em;color:#666}
.images img{image-rendering:pixelated;border:1px solid #ccc;background:#eee}
pre{white-space:pre-wrap;word-break:break-word;background:#f7f7f9;padding:6px;margin:0;
 border-radius:4px;font-size:.85em}
details.model-text ol{padding-left:1.5em;margin:.3em 0}details.model-text li pre{padding:2px 6px}
table.dist{width:100%}table.dist td.bar{width:50%;vertical-align:middle}
table.dist th[scope=row]{white-space:nowrap;font-weight:normal}
table.dist td.bar span{display:block;height:.9em;background:#4682dc;min-width:1px}
table.dist tr.chosen td.bar span{background:#e67828}table.dist tr.chosen th{font-weight:700}
.mark{color:#e67828;font-size:.85em}td.p,td.score,th.score{text-align:right;
 font-variant-numeric:tabular-nums}
dl.outcome{display:grid;grid-template-columns:auto 1fr;gap:2px 12px;margin-top:10px}
dl.outcome dt{color:#555}dl.outcome dd{margin:0;font-variant-numeric:tabular-nums}
.taken{color:#e67828}.no-prompt{color:#666;font-style:italic}
pre.generated{white-space:pre-wrap;word-break:break-all}
.answer.valid{color:#1a7f37}.answer.invalid{color:#b42318}
"""

_SCRIPT = """
(() => {
  const episodes = Array.from(document.querySelectorAll("section.episode"));
  const steps = episodes.map(e => Array.from(e.querySelectorAll("article.step")));
  const rows = Array.from(document.querySelectorAll("#episodes tbody tr"));
  const position = document.getElementById("position");
  if (!episodes.length) return;
  let ep = 0, st = 0;
  function show(e, s) {
    e = Math.max(0, Math.min(episodes.length - 1, e));
    s = Math.max(0, Math.min(steps[e].length - 1, s));
    steps[ep][st].classList.remove("current");
    episodes.forEach((x, i) => x.classList.toggle("current", i === e));
    rows.forEach((x, i) => x.classList.toggle("current", i === e));
    ep = e; st = s;
    const here = steps[e][s];
    here.classList.add("current");
    const last = steps[e].length - 1;
    position.textContent = "episode " + (e + 1) + " of " + episodes.length + " \\u00b7 " +
      (s === last ? "final observation" : "step " + (s + 1) + " of " + last);
    document.body.dataset.current = here.id;
    // "#at=ID", not "#ID": a fragment naming an element would scroll the page to it.
    try { history.replaceState(null, "", "#at=" + here.id); } catch (err) { /* file: */ }
  }
  const nav = {
    "next-step": () => st < steps[ep].length - 1 ? show(ep, st + 1) : show(ep + 1, 0),
    "prev-step": () => st > 0 ? show(ep, st - 1) : ep > 0 && show(ep - 1, steps[ep - 1].length - 1),
    "next-episode": () => show(ep + 1, 0),
    "prev-episode": () => show(ep - 1, 0),
    "first-step": () => show(ep, 0),
    "last-step": () => show(ep, steps[ep].length - 1),
  };
  const keys = {ArrowRight: "next-step", ArrowLeft: "prev-step", ArrowDown: "next-episode",
    ArrowUp: "prev-episode", n: "next-episode", p: "prev-episode", PageDown: "next-episode",
    PageUp: "prev-episode", Home: "first-step", End: "last-step"};
  document.addEventListener("keydown", ev => {
    if (ev.ctrlKey || ev.metaKey || ev.altKey) return;
    const action = keys[ev.key];
    if (action) { ev.preventDefault(); nav[action](); }
  });
  document.querySelectorAll("button[data-nav]").forEach(b =>
    b.addEventListener("click", () => nav[b.dataset.nav]()));
  document.querySelectorAll("button[data-episode]").forEach(b =>
    b.addEventListener("click", () => show(Number(b.dataset.episode), 0)));
  const start = document.getElementById(location.hash.replace(/^#(at=)?/, ""));
  if (start && start.matches("article.step")) {
    show(Number(start.dataset.episode), Number(start.dataset.step));
  } else {
    show(0, 0);
  }
})();
"""

_CONTROLS = (
    '<nav class="controls"><button data-nav="prev-episode" title="previous episode (&#8593; or p)">'
    "&#9664;&#9664; episode</button><button data-nav=\"prev-step\" title=\"previous step "
    '(&#8592;)">&#9664; step</button><span id="position">episode 1</span>'
    '<button data-nav="next-step" title="next step (&#8594;)">step &#9654;</button>'
    '<button data-nav="next-episode" title="next episode (&#8595; or n)">episode '
    '&#9654;&#9654;</button><span class="keys">keys: &#8592; &#8594; steps, &#8593; &#8595; '
    "(or p n) episodes, Home End</span></nav>"
)


def _page(title: str, body: str, script: str = "") -> str:
    js = f"<script>{script}</script>" if script else ""
    noscript = "<noscript><style>article.step,section.episode>.summary{display:block}" \
               "</style></noscript>" if script else ""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1">'
            f"<title>{_e(title)}</title><style>{_STYLE}</style>{noscript}</head>"
            f"<body>{body}{js}</body></html>\n")


def episode_report_html(records: Sequence[EpisodeRecord], action_names: Sequence[str], *,
                        title: str = "vlmagent episodes", meta: Mapping[str, Any] | None = None,
                        score_name: str | None = None) -> str:
    """The episode viewer: a summary per episode, then every step (observation, the image
    as the model received it, description, prompt, action distribution with the chosen
    action, log-likelihoods when ``score_name`` names them, V(s), reward, flags) and the
    final observation; buttons and keys move between steps and episodes."""
    if not records:
        raise ValueError("no recorded episodes")
    names = list(action_names)
    overview = "".join(
        f'<tr data-episode="{i}"><td><button data-episode="{i}">episode {i + 1}</button></td>'
        f"<td>{r.seed}</td><td>{r.ret:g}</td><td>{r.length}</td>"
        f"<td>{'success' if r.success else 'failure'}</td></tr>"
        for i, r in enumerate(records)
    )
    sections = []
    for i, record in enumerate(records):
        so_far, steps = 0.0, []
        for t, step in enumerate(record.steps):
            steps.append(_step_html(i, t, step, names, score_name, so_far, record.length))
            so_far += step.reward
        steps.append(_final_html(i, record))
        sections.append(
            f'<section class="episode" id="e{i}" data-episode="{i}" data-seed="{record.seed}" '
            f'data-return="{record.ret!r}" data-length="{record.length}" '
            f'data-success="{int(record.success)}"><h2 class="summary">Episode {i + 1} of '
            f"{len(records)}: {_episode_summary(record)}</h2>{''.join(steps)}</section>"
        )
    body = (
        f"<header><h1>{_e(title)}</h1>{_meta_table(meta or {})}</header>"
        '<table id="episodes" class="grid"><thead><tr><th>episode</th><th>env seed</th>'
        "<th>return</th><th>length</th><th>outcome</th></tr></thead>"
        f"<tbody>{overview}</tbody></table>{_CONTROLS}<main>{''.join(sections)}</main>"
    )
    return _page(title, body, _SCRIPT)


#: The result-row keys an evaluation's page header shows (see :func:`result_meta`).
META_KEYS = ("kind", "env", "agent", "model", "checkpoint", "global_step", "seed", "greedy",
             "episodes", "mean_return", "success_rate", "mean_length")


def result_meta(row: Mapping[str, Any]) -> dict[str, Any]:
    """The page header of an evaluation: the settings and summary of its result row
    (:func:`vlmagent.runs.result_row`), and the vlmagent version."""
    from vlmagent import __version__

    meta: dict[str, Any] = {}
    for key in META_KEYS:
        value = row.get(key)
        if value is not None:
            meta[key.replace("_", " ")] = f"{value:.3f}" if isinstance(value, float) else value
    meta["vlmagent"] = __version__
    return meta


def write_episode_report(path: Path | str, records: Sequence[EpisodeRecord], agent: Any, *,
                         title: str, meta: Mapping[str, Any] | None = None) -> int:
    """:func:`episode_report_html` of ``agent``'s recorded episodes, written atomically to
    ``path``; returns the page's size in bytes."""
    page = episode_report_html(records, agent.action_names, title=title, meta=meta,
                               score_name=agent.score_name)
    return write_page(path, page)


def compare_report_html(result: Mapping[str, Any], figure_png: bytes, *,
                        title: str = "vlmagent compare") -> str:
    """``vlmagent compare``'s figure (inline PNG), one summary table per env, the findings
    and the run folders behind each label, as one page (``result``: what
    :func:`vlmagent.compare.compare` returns)."""
    from vlmagent.compare import (
        FINDINGS_COLUMNS,
        SUMMARY_COLUMNS,
        findings_cells,
        summary_cells,
    )

    def table(columns: Sequence[str], rows: Sequence[Sequence[str]], cls: str) -> str:
        head = "".join(f"<th>{_e(c)}</th>" for c in columns)
        body = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>"
                       for row in rows)
        return (f'<table class="grid {cls}"><thead><tr>{head}</tr></thead>'
                f"<tbody>{body}</tbody></table>")

    uri = "data:image/png;base64," + base64.b64encode(figure_png).decode("ascii")
    parts = [f"<h1>{_e(title)}</h1>", _meta_table(dict(result.get("settings") or {})),
             f'<h2>Figure</h2><img class="figure" alt="return vs env steps" src="{uri}" '
             f'style="max-width:100%">']
    envs: dict[str, list[dict[str, Any]]] = {}
    for row in result.get("table") or []:
        envs.setdefault(row["env"], []).append(row)
    for env, rows in envs.items():
        parts.append(f'<h2 class="env">{_e(env)}</h2>')
        parts.append(table(SUMMARY_COLUMNS, [summary_cells(r) for r in rows], "summary"))
    found = result.get("findings") or []
    parts.append("<h2>Findings (paired on the same evaluation episodes)</h2>")
    if found:
        parts.append(table(FINDINGS_COLUMNS, [findings_cells(r) for r in found], "findings"))
    else:
        parts.append('<p class="no-prompt">No finding has both of its sides (each needs '
                     "evaluation results with per-episode returns on the same seeds).</p>")
    runs = [(env, label, path) for env, labels in (result.get("envs") or {}).items()
            for label, entry in labels.items() for path in entry.get("runs", [])]
    if runs:
        parts.append("<h2>Run folders</h2>")
        parts.append(table(("env", "label", "folder"), runs, "runs"))
    return _page(title, "".join(parts))


def write_compare_report(path: Path | str, result: Mapping[str, Any], *,
                         title: str = "vlmagent compare") -> int:
    """:func:`compare_report_html` with the figure compare wrote (``result["png"]``), written
    atomically to ``path``; returns the page's size in bytes."""
    png = result.get("png")
    if not png:
        raise VlmAgentError("compare wrote no figure to put in the HTML report")
    return write_page(path, compare_report_html(result, Path(png).read_bytes(), title=title))


# ---------------------------------------------------------------- in a browser


@dataclass(frozen=True)
class PageView:
    """What headless Chromium shows of an episode page at one moment."""

    #: Ids of the visible steps (exactly one on a working page).
    visible: list[str]
    #: The navigation bar's position text.
    position: str
    #: The visible observation image's box in the screenshot: (x, y, width, height).
    image_box: tuple[int, int, int, int]
    #: Whether that image decoded (``complete`` and a natural width above 0).
    image_loaded: bool
    #: How far the page is scrolled down, in CSS pixels.
    scroll_y: int
    #: The viewport as PNG bytes.
    screenshot: bytes


_PROBE = """(() => {
  const shown = Array.from(document.querySelectorAll("article.step"))
    .filter(a => a.getClientRects().length > 0);
  const img = shown.length ? shown[0].querySelector("img.obs") : null;
  const r = img ? img.getBoundingClientRect() : {x: 0, y: 0, width: 0, height: 0};
  return {visible: shown.map(a => a.id),
          position: document.getElementById("position").textContent,
          box: [r.x, r.y, r.width, r.height].map(Math.round), scroll: window.scrollY,
          loaded: !!img && img.complete && img.naturalWidth > 0};
})()"""


def browse(path: Path | str, keys: Sequence[str] = (), *, width: int = 1280,
           height: int = 900) -> list[PageView]:
    """Open an episode page in headless Chromium (:mod:`vlmagent.chromium`) and return
    what it shows after loading and after each key press in ``keys``, with screenshots.

    Raises :class:`vlmagent.chromium.DevToolsError` when Chromium is missing or fails.
    """
    from vlmagent.chromium import Chromium

    def view(browser: Chromium) -> PageView:
        shot = browser.screenshot()
        probe = browser.evaluate(_PROBE)
        x, y, w, h = probe["box"]
        return PageView(list(probe["visible"]), str(probe["position"]), (x, y, w, h),
                        bool(probe["loaded"]), int(probe["scroll"]), shot)

    with Chromium(width=width, height=height) as browser:
        browser.open(Path(path))
        views = [view(browser)]
        for key in keys:
            browser.press(key)
            views.append(view(browser))
    return views


def image_is_blank(png: bytes, box: tuple[int, int, int, int]) -> bool:
    """Whether the ``box`` of a screenshot is one flat colour (nothing rendered there)."""
    from PIL import Image

    x, y, w, h = box
    with Image.open(io.BytesIO(png)) as im:
        crop = np.asarray(im.convert("RGB").crop((x, y, x + w, y + h)), dtype=np.float64)
    return crop.size == 0 or float(crop.std()) < 1.0
