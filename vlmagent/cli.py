"""The `vlmagent` command line: describe, zeroshot, train, eval, compare.

Thin by design: each command parses options, calls the library (:mod:`vlmagent.runs`,
:mod:`vlmagent.grid`, ...) and hands the result to :mod:`vlmagent.console` to print. The
options of the settings (PPO, VLM, CNN, env) are generated from their config dataclasses
(:mod:`vlmagent.settings`). Heavy imports (torch, transformers, peft) happen inside the
commands, so ``vlmagent --help`` and ``vlmagent describe`` start fast. SIGTERM is Ctrl-C
(:func:`vlmagent.ppo.runio.sigterm_as_ctrl_c`). Errors a user can cause are raised as
:class:`~vlmagent.errors.VlmAgentError` and printed as one line with exit code 2.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from vlmagent import console as show
from vlmagent.agents import kind_options
from vlmagent.agents.config import CNNConfig, VLMConfig
from vlmagent.agents.lineup import DEFAULT_GRID_AGENTS, kinds, policy_help
from vlmagent.envs.config import EnvConfig
from vlmagent.errors import VlmAgentError
from vlmagent.ppo.config import PPOConfig
from vlmagent.settings import OptionGroup, with_options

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
    """Turn VlmAgentError into one line on stderr and exit code 2 (no traceback); a
    Ctrl-C outside training's own handler (loading a model, evaluating) into one line
    and exit code 130."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except VlmAgentError as e:
            if _debug():
                raise
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except KeyboardInterrupt:
            if _debug():
                raise
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None

    return wrapper  # type: ignore[return-value]


def _debug() -> bool:
    """``--debug`` or ``VLMAGENT_DEBUG=1``: user errors show their traceback too."""
    return os.environ.get("VLMAGENT_DEBUG", "").strip().lower() in ("1", "true", "yes")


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
    debug: Annotated[
        bool, typer.Option("--debug", help="Show tracebacks, also of user errors "
                           "(or set VLMAGENT_DEBUG=1).")
    ] = False,
) -> None:
    """Train vision-language models as PPO policies in image+text gridworlds.

    Every state is an RGB image plus an English description; a VLM scores one prompt per
    action and the softmax over their log-likelihoods is the policy (Bonetta et al., 2024).
    """
    if debug:
        os.environ["VLMAGENT_DEBUG"] = "1"


# ------------------------------------------------------------------ options
# Generated from the config dataclasses; each command receives the settings the user gave.
ENV_OPTIONS = OptionGroup("env_opts", EnvConfig, panel="Environment")
VLM_OPTIONS = OptionGroup("vlm", VLMConfig, panel="VLM policy")
PPO_OPTIONS = OptionGroup("ppo", PPOConfig, panel="PPO: {section} (default: the preset's value)",
                          show_default=False)
CNN_OPTIONS = OptionGroup("cnn", CNNConfig, panel="CNN policy", prefix="cnn")

EnvOpt = Annotated[str, typer.Option("--env", "-e", help="Environment: frozenlake, fetch, "
                                     "gotoredballgrey, or any MiniGrid-*/BabyAI-* id.")]
SeedOpt = Annotated[int, typer.Option("--seed", "-s", help="Random seed.")]
JsonOpt = Annotated[
    bool, typer.Option("--json", help="Print machine-readable JSON instead of tables.")
]
DryRunOpt = Annotated[bool, typer.Option(
    "--dry-run", help="Print the model family, parameter counts and weight memory, then exit "
    "(works on a directory holding only config.json).")]
EpisodesOpt = Annotated[int, typer.Option("--episodes", help="Evaluation episodes.")]
GreedyOpt = Annotated[bool, typer.Option("--greedy", help="Take the most likely action.")]
HtmlOpt = Annotated[Path | None, typer.Option(
    "--html", help="Write one self-contained HTML page of the episodes, step by step: the image "
    "(also as the model received it), description, prompt, action probabilities "
    "(log-likelihoods for a VLM), value, reward. Arrow keys move between steps.")]


def _one_of(names: tuple[str, ...]) -> str:
    return " or ".join(repr(n) for n in names)


def env_options(given: dict[str, Any]) -> dict[str, Any]:
    """The env options of a command: the given ones, the rest at their defaults."""
    return EnvConfig.from_options(given).to_options()


def _check_html(html: Path | None) -> None:
    if html is not None:
        from vlmagent.viewer import check_html_path

        check_html_path(html)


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
@with_options(ENV_OPTIONS)
def describe(
    env_opts: dict[str, Any],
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
) -> None:
    """Show what the agent sees: the English description (and image) of each state."""
    from vlmagent.describe_cmd import describe_steps
    from vlmagent.runs import default_run_dir

    if steps < 0:
        raise VlmAgentError(f"--steps must be >= 0, not {steps}")
    if render and out is None:
        out = default_run_dir("describe", env, seed=seed)
    records = describe_steps(env, seed=seed, steps=steps, out=out if render else None,
                             **env_options(env_opts))
    show.print_steps(records, json_)


# ------------------------------------------------------------------ zeroshot
@app.command(
    epilog=(
        "Examples:\n\n"
        "  vlmagent zeroshot --env fetch --model HuggingFaceM4/idefics-9b-instruct\n\n"
        "  vlmagent zeroshot --env frozenlake --agent random --episodes 100 --json\n\n"
        "  vlmagent zeroshot --env fetch --model ./my-model --dry-run --json"
    )
)
@user_errors
@with_options(VLM_OPTIONS, ENV_OPTIONS)
def zeroshot(
    vlm: dict[str, Any],
    env_opts: dict[str, Any],
    env: EnvOpt = "fetch",
    agent: Annotated[
        str, typer.Option("--agent", help="vlm (the untrained model) or random.")
    ] = "vlm",
    episodes: EpisodesOpt = 20,
    seed: SeedOpt = 0,
    greedy: GreedyOpt = False,
    json_: JsonOpt = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Result folder (default: runs/zeroshot/ENV-AGENT-seedS)."),
    ] = None,
    dry_run: DryRunOpt = False,
    html: HtmlOpt = None,
) -> None:
    """Evaluate the untrained VLM (no PPO) or the random agent on fixed evaluation seeds."""
    from vlmagent.envs import resolve

    if episodes < 1:
        raise VlmAgentError(f"--episodes must be >= 1, not {episodes}")
    _check_html(html)
    if agent not in kinds(trains=False):
        raise VlmAgentError(f"--agent must be {_one_of(kinds(trains=False))} for zeroshot, "
                            f"not {agent!r}")
    _, env = resolve(env)
    env_opts = env_options(env_opts)
    opts = kind_options(agent, {VLM_OPTIONS.name: vlm})
    if dry_run:
        if agent != "vlm":
            raise VlmAgentError("--dry-run describes a VLM; use it with --agent vlm")
        _dry_run(env, env_opts, opts, json_)
        return
    from vlmagent import runs

    console = show.make_console()
    with show.loading(console, "model", json_ or agent != "vlm"):
        policy = runs.build_agent(agent, env, env_opts, opts)
    name = runs.run_name(agent, runs.agent_policy(policy))
    out = out or runs.default_run_dir("zeroshot", env, name, seed)
    with show.episode_progress(env, episodes, quiet=json_) as on_episode:
        ev = runs.evaluate_to_result(
            policy, env, out, kind="zeroshot", episodes=episodes, seed=seed, greedy=greedy,
            env_options=env_opts, on_episode=on_episode, html=html,
            html_title=f"{env}: {agent} zero-shot",
        )
    title = f"{env}: {agent} zero-shot ({ev.row['model'] or 'uniform'})"
    show.print_result(console, ev, title, html, json_)


def _dry_run(env: str, env_opts: dict[str, Any], opts: dict[str, Any], json_: bool,
             minibatch_size: int | None = None) -> None:
    """Parameter counts and the peak training memory estimate (for one PPO minibatch of
    ``minibatch_size`` states on ``env``'s prompts; the default preset's without it)."""
    from vlmagent.agents.dry_run import dry_run_report
    from vlmagent.envs import action_names

    report = dry_run_report(VLMConfig(**opts), len(action_names(env, **env_opts)), env=env,
                            env_options=env_opts, minibatch_size=minibatch_size)
    show.print_report(report, json_)


# ------------------------------------------------------------------ train
@app.command(
    epilog=(
        "Examples:\n\n"
        "  vlmagent train --env fetch\n\n"
        "  vlmagent train --env frozenlake --agent cnn --total-steps 100000 --seed 2\n\n"
        "  vlmagent train --env fetch --model HuggingFaceM4/idefics-9b-instruct --preset paper\n\n"
        "  vlmagent train --resume runs/train/fetch-vlm-seed1\n\n"
        "  accelerate launch --multi_gpu --num_processes 2 -m vlmagent train --env fetch"
    )
)
@user_errors
@with_options(PPO_OPTIONS, VLM_OPTIONS, CNN_OPTIONS, ENV_OPTIONS)
def train(
    ppo: dict[str, Any],
    vlm: dict[str, Any],
    cnn: dict[str, Any],
    env_opts: dict[str, Any],
    env: EnvOpt = "fetch",
    agent: Annotated[str, typer.Option("--agent", help="vlm (LoRA + value head) or cnn.")] = "vlm",
    preset: Annotated[
        str, typer.Option("--preset", help="PPO settings: 'default' (CPU-sized) or 'paper'.")
    ] = "default",
    out: Annotated[
        Path | None, typer.Option("--out", help="Run folder (default: runs/train/ENV-AGENT-seedS).")
    ] = None,
    resume: Annotated[
        Path | None, typer.Option("--resume", help="Continue this run folder exactly.")
    ] = None,
    dry_run: DryRunOpt = False,
    json_: JsonOpt = False,
    tensorboard: Annotated[
        bool, typer.Option("--tensorboard", help="Also write TensorBoard events.")
    ] = False,
    html: Annotated[
        Path | None,
        typer.Option(
            "--html",
            help="Write the closing held-out evaluation's first episodes as one "
            "self-contained HTML page, step by step (see eval --html).",
        ),
    ] = None,
) -> None:
    """Train a VLM (LoRA adapters + value head) or a CNN agent with PPO."""
    from vlmagent import runs

    if resume is not None:
        with show.training_progress(quiet=json_) as on_update:
            result = runs.continue_training(resume, total_steps=ppo.get("total_steps"),
                                            on_update=on_update, tensorboard=tensorboard,
                                            html=html)
        _finish_training(result, json_)
        return
    if agent not in kinds(trains=True):
        raise VlmAgentError(f"--agent must be {_one_of(kinds(trains=True))}, not {agent!r}")
    from vlmagent.envs import resolve

    _, env = resolve(env)
    env_opts = env_options(env_opts)
    config = runs.ppo_config(agent, preset, ppo)
    opts = runs.agent_options(agent, preset,
                              kind_options(agent, {VLM_OPTIONS.name: vlm, CNN_OPTIONS.name: cnn}))
    if dry_run:
        if agent == "vlm":
            _dry_run(env, env_opts, opts, json_,
                     minibatch_size=max(1, config.batch_size // config.num_minibatches))
        else:
            show.print_report(runs.cnn_dry_run_report(env, env_opts, opts, config.seed), json_)
        return
    out = out or runs.default_run_dir("train", env, runs.run_name(agent, opts.get("policy")),
                                config.seed)
    with show.training_progress(quiet=json_) as on_update:
        result = runs.start_training(agent, env, config, out, env_options=env_opts,
                                     agent_options=opts, on_update=on_update,
                                     tensorboard=tensorboard, html=html)
    _finish_training(result, json_)


def _finish_training(result: Any, json_: bool) -> None:
    if int(os.environ.get("RANK", "0")) != 0:  # accelerate/torchrun: the main process reports
        raise typer.Exit(130 if result.interrupted else 0)
    show.print_training_result(result, json_)
    if result.interrupted:
        raise typer.Exit(130)


# ------------------------------------------------------------------ eval
@app.command(
    name="eval",
    epilog=(
        "Examples:\n\n"
        "  vlmagent eval --checkpoint runs/train/fetch-vlm-seed1/final\n\n"
        "  vlmagent eval --checkpoint runs/train/fetch-vlm-seed1 --episodes 100 --json\n\n"
        "  vlmagent eval --checkpoint runs/train/fetch-vlm-seed1/final --gif episode.gif\n\n"
        "  vlmagent eval --checkpoint runs/train/fetch-vlm-seed1 --episodes 3 --html report.html"
    ),
)
@user_errors
def eval_(
    checkpoint: Annotated[Path, typer.Option(
        "--checkpoint", "-c", help="A checkpoint folder, or a run folder (its latest).")],
    episodes: EpisodesOpt = 20,
    seed: SeedOpt = 0,
    greedy: GreedyOpt = False,
    gif: Annotated[Path | None, typer.Option(
        "--gif", help="Write an animated GIF of one episode with the action probabilities.")
    ] = None,
    json_: JsonOpt = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Result folder (default: runs/eval/ENV-AGENT-seedS)."),
    ] = None,
    html: HtmlOpt = None,
) -> None:
    """Evaluate a trained checkpoint on the fixed evaluation seeds."""
    from vlmagent import runs

    if episodes < 1:
        raise VlmAgentError(f"--episodes must be >= 1, not {episodes}")
    _check_html(html)
    console = show.make_console()
    with show.loading(console, "checkpoint", json_):
        policy, info = runs.load_for_eval(checkpoint)
    env, env_opts = info["env"], dict(info.get("env_options") or {})
    title = f"{env}: {policy.kind} checkpoint at step {info.get('global_step')}"
    name = runs.run_name(policy.kind, runs.agent_policy(policy))
    out = out or runs.default_run_dir("eval", env, name, seed)
    with show.episode_progress(env, episodes, quiet=json_) as on_episode:
        ev = runs.evaluate_to_result(
            policy, env, out, kind="eval", episodes=episodes, seed=seed, greedy=greedy,
            env_options=env_opts, on_episode=on_episode, gif=gif, html=html, html_title=title,
            extra={"checkpoint": str(Path(checkpoint).resolve()),
                   "global_step": info.get("global_step")},
        )
    show.print_result(console, ev, title, html, json_)


# ------------------------------------------------------------------ compare
@app.command(
    epilog=(
        "Examples:\n\n"
        "  vlmagent compare runs/train runs/zeroshot --out fig2.png\n\n"
        "  vlmagent compare --env fetch --env frozenlake --env gotoredballgrey "
        "--agents vlm,zeroshot,cnn,random --seeds 3 --total-steps 20000\n\n"
        "  vlmagent compare runs/compare --json\n\n"
        "  vlmagent compare runs/train runs/zeroshot --html report.html"
    )
)
@user_errors
@with_options(ENV_OPTIONS)
def compare(
    env_opts: dict[str, Any],
    run_dirs: Annotated[list[Path] | None, typer.Argument(
        help="Run folders (train runs, zeroshot/eval results), searched at any depth.")
    ] = None,
    env: Annotated[
        list[str] | None,
        typer.Option("--env", "-e", help="Run the grid on this env (repeat for several)."),
    ] = None,
    agents: Annotated[
        str, typer.Option("--agents", help="Grid agents, comma-separated: "
                          f"{','.join(DEFAULT_GRID_AGENTS)} ({policy_help()}).")
    ] = ",".join(DEFAULT_GRID_AGENTS),
    seeds: Annotated[int, typer.Option("--seeds", help="Grid seeds per (env, agent).")] = 3,
    total_steps: Annotated[
        int, typer.Option("--total-steps", help="Grid: env steps per PPO run.")
    ] = 4096,
    model: Annotated[
        str | None,
        typer.Option("--model", "-m", help="Grid: the VLM (hub id or local model directory)."),
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", help="Grid: evaluation episodes per agent and seed.")
    ] = 20,
    record: Annotated[
        int, typer.Option("--record", help="Grid: keep this many of each env and "
                          "agent's first-seed evaluation episodes step by step, for --html.")
    ] = 1,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="With run folders: the PNG to write (default runs/compare.png). "
            "With --env: the grid folder (default runs/compare), figure in it.",
        ),
    ] = None,
    smooth: Annotated[
        int, typer.Option("--smooth", help="Trailing moving average over this many updates.")
    ] = 5,
    source: Annotated[
        str, typer.Option("--source", help="Curves from 'metrics' (training) or 'eval' episodes.")
    ] = "metrics",
    json_: JsonOpt = False,
    html: Annotated[Path | None, typer.Option(
        "--html", help="Also write the figure, the tables and the findings as one "
        "self-contained HTML page.")] = None,
) -> None:
    """The paper's Figure 2: return vs env steps per env and agent, mean +- std over seeds."""
    from vlmagent import compare as cmp
    from vlmagent import grid
    from vlmagent.runs import RUNS_ROOT, default_run_dir

    _check_html(html)
    if env:
        grid_dir = out or default_run_dir("compare")
        png = grid_dir / "compare.png"
        with show.GridBars(quiet=json_) as bars:
            done = grid.run_grid(
                grid_dir, env, [a.strip() for a in agents.split(",") if a.strip()], seeds,
                total_steps=total_steps, episodes=episodes, model=model,
                env_options=env_options(env_opts), progress=bars, record=record,
            )
        if done.interrupted is not None:
            typer.echo(f"{done.interrupted.message}\ngrid stopped; run the same command to "
                       "continue")
            raise typer.Exit(130)
        if done.busy:
            typer.echo(f"{len(done.busy)} run(s) of the grid are being trained by another "
                       "process; run the same command when they finish to compare", err=True)
            raise typer.Exit(75)  # EX_TEMPFAIL: try again later
        paths = [grid_dir] + list(run_dirs or [])
    else:
        if not run_dirs:
            raise VlmAgentError("give run folders to compare, or --env to run the grid")
        png = out or RUNS_ROOT / "compare.png"
        paths = list(run_dirs)
    result = cmp.compare(paths, png, smooth=smooth, source=source)
    size = None
    if html is not None:
        from vlmagent.viewer import write_compare_report

        size = write_compare_report(html, result)
        result["html"] = str(html)
    show.print_compare(result, html, size, json_)


def main() -> None:
    """Console-script entry point."""
    from vlmagent.ppo.runio import sigterm_as_ctrl_c

    sigterm_as_ctrl_c()
    app(prog_name="vlmagent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
