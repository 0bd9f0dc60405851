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

This module holds the two pages and the public API; the page's shell (style, script,
escaping) and safe writing are :mod:`vlmagent.viewer_page`'s, an episode's per-step
pieces :mod:`vlmagent.viewer_steps`'s. Their public names are importable from here.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlmagent.errors import VlmAgentError
from vlmagent.evaluate import EpisodeRecord
from vlmagent.viewer_page import (
    HTML_SUFFIXES,
    VIEWER_CONTROLS,
    VIEWER_SCRIPT,
    check_html_path,
    esc,
    meta_table,
    page_html,
    write_page,
)
from vlmagent.viewer_steps import (
    DISPLAY_PX,
    episode_summary,
    final_html,
    png_bytes,
    png_data_uri,
    step_html,
)

__all__ = [
    "DISPLAY_PX",
    "HTML_SUFFIXES",
    "META_KEYS",
    "PageView",
    "browse",
    "check_html_path",
    "compare_report_html",
    "episode_report_html",
    "image_is_blank",
    "png_bytes",
    "png_data_uri",
    "result_meta",
    "write_compare_report",
    "write_episode_report",
    "write_page",
]


# ---------------------------------------------------------------- pages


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
            steps.append(step_html(i, t, step, names, score_name, so_far, record.length))
            so_far += step.reward
        steps.append(final_html(i, record))
        sections.append(
            f'<section class="episode" id="e{i}" data-episode="{i}" data-seed="{record.seed}" '
            f'data-return="{record.ret!r}" data-length="{record.length}" '
            f'data-success="{int(record.success)}"><h2 class="summary">Episode {i + 1} of '
            f"{len(records)}: {episode_summary(record)}</h2>{''.join(steps)}</section>"
        )
    body = (
        f"<header><h1>{esc(title)}</h1>{meta_table(meta or {})}</header>"
        '<table id="episodes" class="grid"><thead><tr><th>episode</th><th>env seed</th>'
        "<th>return</th><th>length</th><th>outcome</th></tr></thead>"
        f"<tbody>{overview}</tbody></table>{VIEWER_CONTROLS}<main>{''.join(sections)}</main>"
    )
    return page_html(title, body, VIEWER_SCRIPT)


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
                        title: str = "vlmagent compare",
                        episodes: Sequence[tuple[str, str, str, str]] = ()) -> str:
    """``vlmagent compare``'s figure (inline PNG), one summary table per env, the findings
    and the run folders behind each label, as one page (``result``: what
    :func:`vlmagent.compare.compare` returns). ``episodes``: (env, label, run folder, link)
    of the recorded episodes' pages to link."""
    from vlmagent.compare import (
        FINDINGS_COLUMNS,
        SUMMARY_COLUMNS,
        findings_cells,
        summary_cells,
    )

    def table(columns: Sequence[str], rows: Sequence[Sequence[str]], cls: str) -> str:
        head = "".join(f"<th>{esc(c)}</th>" for c in columns)
        body = "".join("<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>"
                       for row in rows)
        return (f'<table class="grid {cls}"><thead><tr>{head}</tr></thead>'
                f"<tbody>{body}</tbody></table>")

    uri = "data:image/png;base64," + base64.b64encode(figure_png).decode("ascii")
    parts = [f"<h1>{esc(title)}</h1>", meta_table(dict(result.get("settings") or {})),
             f'<h2>Figure</h2><img class="figure" alt="return vs env steps" src="{uri}" '
             f'style="max-width:100%">']
    envs: dict[str, list[dict[str, Any]]] = {}
    for row in result.get("table") or []:
        envs.setdefault(row["env"], []).append(row)
    for env, rows in envs.items():
        parts.append(f'<h2 class="env">{esc(env)}</h2>')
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
    if episodes:
        parts.append("<h2>Recorded episodes (step by step)</h2>")
        body = "".join(f"<tr><td>{esc(env)}</td><td>{esc(label)}</td><td>{esc(run)}</td>"
                       f'<td><a href="{esc(href)}">{esc(href)}</a></td></tr>'
                       for env, label, run, href in episodes)
        parts.append('<table class="grid episodes"><thead><tr><th>env</th><th>label</th>'
                     f"<th>run</th><th>page</th></tr></thead><tbody>{body}</tbody></table>")
    return page_html(title, "".join(parts))


def write_compare_report(path: Path | str, result: Mapping[str, Any], *,
                         title: str = "vlmagent compare") -> int:
    """:func:`compare_report_html` with the figure compare wrote (``result["png"]``), written
    atomically to ``path``; returns the size in bytes of it and the episode pages it links.

    A result folder with recorded episodes (:data:`~vlmagent.rundir.EPISODES_PAGE`, written by
    ``compare --env ... --record N``) has its page copied into the folder ``PATH-episodes/``
    beside the report (as ``ENV-RUN.html``) and linked, so the report and its episodes move
    together (e.g. into ``docs/``)."""
    from vlmagent.fileio import write_text_atomic
    from vlmagent.rundir import EPISODES_PAGE

    png = result.get("png")
    if not png:
        raise VlmAgentError("compare wrote no figure to put in the HTML report")
    path = check_html_path(path)
    folder = path.parent / f"{path.stem}-episodes"
    links, size = [], 0
    for env, labels in (result.get("envs") or {}).items():
        for label, entry in labels.items():
            for run in entry.get("runs", []):
                page = Path(run) / EPISODES_PAGE
                if not page.is_file():
                    continue
                name = f"{env.replace('/', '_')}-{Path(run).name}.html"
                if any(href.endswith("/" + name) for *_, href in links):  # same-named runs
                    name = f"{env.replace('/', '_')}-{Path(run).name}-{len(links)}.html"
                write_text_atomic(folder / name, page.read_text())
                size += (folder / name).stat().st_size
                links.append((env, label, Path(run).name, f"{folder.name}/{name}"))
    return size + write_page(path, compare_report_html(result, Path(png).read_bytes(),
                                                       title=title, episodes=links))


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
