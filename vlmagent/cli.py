"""The `vlmagent` command line: describe, zeroshot, train, eval, compare.

Thin by design: each command parses options, calls the library, and prints. Heavy
imports (torch, transformers, peft) happen inside the commands, so ``vlmagent --help``
and ``vlmagent describe`` start fast. Errors a user can cause are raised as
:class:`~vlmagent.errors.VlmAgentError` and printed as one line with exit code 2.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from vlmagent.errors import VlmAgentError

app = typer.Typer(
    name="vlmagent",
    help="Train vision-language models as PPO policies in image+text gridworlds.",
    rich_markup_mode="rich",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])


def user_errors(fn: F) -> F:
    """Turn VlmAgentError into one line on stderr and exit code 2 (no traceback)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except VlmAgentError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def _console():
    from rich.console import Console

    return Console()


def _version(value: bool) -> None:
    if value:
        from vlmagent import __version__

        typer.echo(f"vlmagent {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = False,
) -> None:
    """Train vision-language models as PPO policies in image+text gridworlds.

    Every state is an RGB image plus an English description; a VLM scores one prompt per
    action and the softmax over their log-likelihoods is the policy (Bonetta et al., 2024).
    """


# ------------------------------------------------------------------ shared options
EnvOpt = Annotated[
    str,
    typer.Option(
        "--env",
        "-e",
        help="Environment: frozenlake, fetch, gotoredballgrey, or any MiniGrid-*/BabyAI-* id.",
    ),
]
SeedOpt = Annotated[int, typer.Option("--seed", "-s", help="Random seed.")]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print machine-readable JSON instead of tables.")
]
ImageSizeOpt = Annotated[
    int, typer.Option("--image-size", help="Side of the square RGB observation, in pixels.")
]
FovOpt = Annotated[
    int,
    typer.Option(
        "--fov", help="FrozenLake: describe traps and walls within this Manhattan distance."
    ),
]
ActionsOpt = Annotated[
    str,
    typer.Option(
        "--actions", help="MiniGrid action set: 'macro' (the paper's five) or 'native' (seven)."
    ),
]


def env_options(image_size: int, fov: int, actions: str) -> dict[str, Any]:
    return {"image_size": image_size, "fov": fov, "actions": actions}


# ------------------------------------------------------------------ describe
@app.command(
    epilog=(
        "Examples:\n\n"
        "  vlmagent describe --env frozenlake --render\n\n"
        "  vlmagent describe --env fetch --seed 3 --steps 5\n\n"
        "  vlmagent describe --env gotoredballgrey --steps 10 --json > steps.jsonl"
    )
)
@user_errors
def describe(
    env: EnvOpt = "frozenlake",
    seed: SeedOpt = 0,
    steps: Annotated[
        int, typer.Option("--steps", "-n", help="Random actions to take after the reset.")
    ] = 0,
    render: Annotated[
        bool, typer.Option("--render", help="Write each observation image as a PNG.")
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Folder for --render PNGs (default: runs/describe/ENV-seedS)."),
    ] = None,
    json_: JsonOpt = False,
    image_size: ImageSizeOpt = 224,
    fov: FovOpt = 1,
    actions: ActionsOpt = "macro",
) -> None:
    """Show what the agent sees: the English description (and image) of each state."""
    from vlmagent.describe_cmd import describe_steps

    if steps < 0:
        raise VlmAgentError(f"--steps must be >= 0, not {steps}")
    if render and out is None:
        out = Path("runs") / "describe" / f"{env.replace('/', '_')}-seed{seed}"
    records = describe_steps(
        env,
        seed=seed,
        steps=steps,
        out=out if render else None,
        **env_options(image_size, fov, actions),
    )
    if json_:
        for rec in records:
            typer.echo(json.dumps(rec))
        return
    console = _console()
    for rec in records:
        _print_step(console, rec)


def _print_step(console: Any, rec: dict[str, Any]) -> None:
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


def main() -> None:
    """Console-script entry point."""
    app(prog_name="vlmagent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
