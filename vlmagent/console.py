"""What the commands show: result tables and summaries, progress bars, the training
progress line. :mod:`vlmagent.cli` computes nothing here and this module decides nothing:
each function prints what a command got back (as one JSON line with ``json_``, else for a
person). rich is imported inside the functions, so ``vlmagent --help`` never loads it.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import typer


def make_console() -> Any:
    """A fresh rich console on stdout."""
    from rich.console import Console

    return Console()


# ------------------------------------------------------------------ tables and summaries
def print_stats(console: Any, row: dict[str, Any], title: str) -> None:
    """The results table zeroshot and eval print."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    columns = ["episodes", "mean return", "success rate", "mean length", "95% CI"]
    cells = [
        str(row["episodes"]),
        f"{row['mean_return']:.3f} ± {row['std_return']:.3f}",
        f"{row['success_rate']:.0%}",
        f"{row['mean_length']:.1f}",
        f"[{row['ci95_low']:.3f}, {row['ci95_high']:.3f}]",
    ]
    if row.get("invalid_share") is not None:  # a generating policy
        columns.append("invalid steps")
        cells.append(f"{row['invalid_share']:.0%}")
    for col in columns:
        table.add_column(col, justify="right")
    table.add_row(*cells)
    console.print(table)


def print_result(console: Any, ev: Any, title: str, html: Path | None, json_: bool) -> None:
    """The end of zeroshot and eval: the table and where the files went."""
    if json_:
        typer.echo(json.dumps(ev.row))
        return
    print_stats(console, ev.row, title)
    console.print(f"results: {ev.result_path}", highlight=False)
    if ev.row.get("gif"):
        console.print(f"gif: {ev.row['gif']}", highlight=False)
    say_html(console, html, ev.html_bytes)


def print_report(report: dict[str, Any], json_: bool) -> None:
    """A dry run's parameter counts and memory estimate."""
    if json_:
        typer.echo(json.dumps(report))
        return
    from rich.table import Table

    table = Table(title="dry run", show_header=False, title_justify="left")
    for k, v in report.items():
        table.add_row(k, f"{v:,}" if isinstance(v, int) else str(v))
    make_console().print(table)


def say_html(console: Any, html: Path | None, size: int | None) -> None:
    if html is not None and size is not None:
        console.print(f"html: {html} ({size / 1e6:.2f} MB)", highlight=False)


def print_steps(records: list[dict[str, Any]], json_: bool) -> None:
    """The states ``describe`` took: one JSON line each, or :func:`print_step` each."""
    if json_:
        for rec in records:
            typer.echo(json.dumps(rec))
        return
    console = make_console()
    for rec in records:
        print_step(console, rec)


def print_step(console: Any, rec: dict[str, Any]) -> None:
    """One state of ``describe``: a panel on a terminal, plain text when piped."""
    from rich.markup import escape
    from rich.panel import Panel

    if rec["step"] == 0 or rec["action"] is None:
        title = f"{rec['env']}  seed {rec['seed']}  reset"
    else:
        end = (
            " [bold]terminated[/]"
            if rec["terminated"]
            else " [bold]truncated[/]"
            if rec["truncated"]
            else ""
        )
        title = (
            f"step {rec['step']}: [cyan]{escape(rec['action'])}[/]  reward {rec['reward']:g}{end}"
        )
    if console.is_terminal:
        console.print(Panel(escape(rec["text"]), title=title, title_align="left", expand=False))
    else:  # piped: plain text, no wrapping, no markup
        from rich.text import Text

        typer.echo(Text.from_markup(title).plain)
        typer.echo(rec["text"])
    if rec["image"]:
        typer.echo(f"image: {rec['image']}")


def print_training_result(result: Any, json_: bool) -> None:
    """The end of ``train``: the run's summary (a :class:`~vlmagent.runs.TrainResult`)."""
    if json_:
        typer.echo(
            json.dumps(
                {
                    "status": result.status,
                    "global_step": result.global_step,
                    "out_dir": str(result.out_dir),
                    "checkpoint": str(result.checkpoint),
                    "last_metrics": result.last_metrics,
                    "heldout": result.heldout,
                    "html": None if result.html is None else str(result.html),
                }
            )
        )
    else:
        typer.echo(result.message)
        if not result.interrupted:
            typer.echo(f"evaluate it with: vlmagent eval --checkpoint {result.checkpoint}")


def print_compare(result: dict[str, Any], html: Path | None, size: int | None,
                  json_: bool) -> None:
    """The end of ``compare``: its tables, findings, and where the files went."""
    if json_:
        typer.echo(json.dumps(result))
        return
    from vlmagent import compare as cmp

    console = make_console()
    for table in cmp.render_tables(result["table"]):
        console.print(table)
    if result["findings"]:
        console.print(cmp.render_findings(result["findings"]))
    console.print(f"figure: {result['png']}", highlight=False)
    if result["findings"]:
        folder = Path(result["png"]).parent
        console.print(f"findings: {folder / 'findings.md'}, {folder / 'findings.json'}",
                      highlight=False)
    say_html(console, html, size)


# ------------------------------------------------------------------ progress
def progress_columns(*extra: Any) -> list[Any]:
    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn

    return [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), *extra,
            TimeElapsedColumn()]


def loading(console: Any, what: str, quiet: bool) -> Any:
    """A spinner while a model or checkpoint loads (nothing with ``quiet``)."""
    return contextlib.nullcontext() if quiet else console.status(f"loading {what}...",
                                                                 spinner="dots")


@contextlib.contextmanager
def episode_progress(label: str, episodes: int, quiet: bool) -> Iterator[Callable[..., None]]:
    """A rich progress bar over evaluation episodes (none with ``quiet``); yields the
    ``on_episode`` callback that feeds it."""
    from rich.progress import Progress, TextColumn

    columns = progress_columns(TextColumn("mean return {task.fields[mean]}"))
    with Progress(*columns, disable=quiet, transient=True) as progress:
        task = progress.add_task(label, total=episodes, mean="-")
        total = [0.0]

        def on_episode(done: int, ret: float, length: int) -> None:
            total[0] += ret
            progress.update(task, completed=done, mean=f"{total[0] / done:.3f}")

        yield on_episode


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


@contextlib.contextmanager
def training_progress(quiet: bool) -> Iterator[Callable[[dict[str, Any]], None] | None]:
    """Yields the trainer's ``on_update``: None with ``quiet``, else the callback that
    feeds a rich progress bar. The bar appears with the first update, so errors while
    loading print alone."""
    if quiet:
        yield None
        return
    from rich.progress import Progress, TextColumn

    progress = Progress(
        *progress_columns(TextColumn(
            "{task.fields[sps]} steps/s  return {task.fields[ret]}  success {task.fields[succ]}"
            "{task.fields[moved]}{task.fields[invalid]}"
        )),
        console=make_console(),
    )
    task: list[Any] = []

    def on_update(m: dict[str, Any]) -> None:
        if not task:
            progress.start()
            task.append(progress.add_task("training", total=m["total_steps"], sps="-",
                                          ret="-", succ="-", moved="", invalid=""))
        progress.update(
            task[0],
            completed=m["global_step"],
            # A batch of whole episodes may end a little past the planned steps.
            total=max(m["total_steps"], m["global_step"]),
            sps=_fmt(m.get("sps"), ".0f"),
            ret=_fmt(m.get("mean_return"), ".3f"),
            succ=_fmt(m.get("success_rate"), ".0%"),
            # How far the policy moved from its start on the probe states, and its entropy.
            moved="" if m.get("probe_kl") is None
            else f"  moved {m['probe_kl']:.3f}  entropy {m['probe_entropy']:.2f}",
            # A generating policy's share of invalid steps in the last rollout.
            invalid="" if m.get("invalid_share") is None
            else f"  invalid {m['invalid_share']:.0%}",
        )

    try:
        yield on_update
    finally:
        progress.stop()


class GridBars:
    """Progress bars of :func:`vlmagent.grid.run_grid` (a :class:`~vlmagent.grid.GridProgress`):
    one over the cells, one over the current cell's steps or episodes."""

    def __init__(self, quiet: bool) -> None:
        from rich.progress import Progress

        self.progress = Progress(*progress_columns(), console=make_console(), disable=quiet)
        self.quiet = quiet
        self.overall: Any = None
        self.task: Any = None

    def __enter__(self) -> GridBars:
        self.progress.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.progress.stop()

    def planned(self, cells: list[Any], todo: list[Any]) -> None:
        done = len(cells) - len(todo)
        self.overall = self.progress.add_task(f"grid ({done} of {len(cells)} done)",
                                              total=len(cells), completed=done)

    def started(self, cell: Any, total: int) -> None:
        self.task = self.progress.add_task(f"{cell.env} {cell.agent} seed {cell.seed}",
                                           total=total)

    def advanced(self, cell: Any, done: int, total: int) -> None:
        self.progress.update(self.task, completed=done, total=total)

    def finished(self, cell: Any) -> None:
        self.progress.remove_task(self.task)
        self.progress.advance(self.overall)

    def busy(self, cell: Any, holder: str) -> None:
        if self.task is not None and self.task in self.progress.task_ids:
            self.progress.remove_task(self.task)
        if not self.quiet:
            self.progress.console.print(f"{cell.env} {cell.agent} seed {cell.seed}: being "
                                        f"trained by pid {holder}, left to it")
