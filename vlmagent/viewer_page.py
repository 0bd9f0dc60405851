"""The shell of vlmagent's self-contained HTML pages, and writing one safely.

A page is ONE file that works opened from disk: the style (:data:`STYLE`, shared by the
episode viewer and compare's report) and the episode viewer's small script
(:data:`VIEWER_SCRIPT`, with its navigation bar :data:`VIEWER_CONTROLS`) are inline and
nothing is fetched. The script only shows one step at a time and moves between them, so
a page without it (``<noscript>``) shows every step at once instead. Every piece of text
goes through :func:`esc`. The page's content is built elsewhere:
:mod:`vlmagent.viewer_steps` (an episode's steps) and :mod:`vlmagent.viewer` (the pages).
"""

from __future__ import annotations

import html
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from vlmagent.errors import VlmAgentError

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


def esc(value: Any) -> str:
    """``value`` as HTML text, quotes escaped too (safe inside attributes)."""
    return html.escape(str(value), quote=True)


def meta_table(meta: Mapping[str, Any]) -> str:
    """A page header's settings as a definition list (None values left out)."""
    items = "".join(f"<div><dt>{esc(k)}</dt><dd>{esc(v)}</dd></div>" for k, v in meta.items()
                    if v is not None)
    return f'<dl class="meta">{items}</dl>' if items else ""


# ---------------------------------------------------------------- template

STYLE = """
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

VIEWER_SCRIPT = """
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

VIEWER_CONTROLS = (
    '<nav class="controls"><button data-nav="prev-episode" title="previous episode (&#8593; or p)">'
    "&#9664;&#9664; episode</button><button data-nav=\"prev-step\" title=\"previous step "
    '(&#8592;)">&#9664; step</button><span id="position">episode 1</span>'
    '<button data-nav="next-step" title="next step (&#8594;)">step &#9654;</button>'
    '<button data-nav="next-episode" title="next episode (&#8595; or n)">episode '
    '&#9654;&#9654;</button><span class="keys">keys: &#8592; &#8594; steps, &#8593; &#8595; '
    "(or p n) episodes, Home End</span></nav>"
)


def page_html(title: str, body: str, script: str = "") -> str:
    """The whole page: ``body`` under ``title`` with :data:`STYLE`, and ``script`` inline
    (with a ``<noscript>`` style that shows every step) when there is one."""
    js = f"<script>{script}</script>" if script else ""
    noscript = "<noscript><style>article.step,section.episode>.summary{display:block}" \
               "</style></noscript>" if script else ""
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width,initial-scale=1">'
            f"<title>{esc(title)}</title><style>{STYLE}</style>{noscript}</head>"
            f"<body>{body}{js}</body></html>\n")

