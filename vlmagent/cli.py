"""The `vlmagent` command line: describe, zeroshot, train, eval, compare.

Thin by design: each command parses options, calls the library, and prints. Heavy
imports (torch, transformers, peft) happen inside the commands, so ``vlmagent --help``
and ``vlmagent describe`` start fast. Errors a user can cause are raised as
:class:`~vlmagent.errors.VlmAgentError` and printed as one line with exit code 2.
"""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from vlmagent.agents.config import VLMConfig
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
            if _debug():
                raise
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


def _debug() -> bool:
    """``--debug`` or ``VLMAGENT_DEBUG=1``: user errors show their traceback too."""
    return os.environ.get("VLMAGENT_DEBUG", "").strip().lower() in ("1", "true", "yes")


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


# VLM policy options (zeroshot and train); the fields of vlmagent.agents.config.VLMConfig.
# Unset options (None) keep the config's default, which the help shows.
_VLM_DEFAULTS = VLMConfig()


def _vd(name: str) -> str:
    return f" (default {getattr(_VLM_DEFAULTS, name)})"


ModelOpt = Annotated[
    str | None,
    typer.Option("--model", "-m", help="Hugging Face hub id or local model directory."),
]
ScoringOpt = Annotated[
    str,
    typer.Option(
        "--scoring",
        help="'prefix': shared prefix, one packed forward per state (fast); "
        "'full': one forward per action (reference).",
    ),
]
ActionNormOpt = Annotated[
    str,
    typer.Option(
        "--action-norm",
        help="Action log-likelihood: 'sum' of its token log-probs (Eq. 1), or divided by its "
        "'token' or 'word' count.",
    ),
]
DtypeOpt = Annotated[
    str, typer.Option("--dtype", help="auto (bf16 on CUDA, fp32 on CPU), bf16, fp32.")
]
DeviceOpt = Annotated[str, typer.Option("--device", help="auto, cpu or cuda.")]
QuantizeOpt = Annotated[
    str,
    typer.Option("--quantize", help="auto (4bit on CUDA, none on CPU), 4bit (NF4), 8bit, none."),
]
LoraROpt = Annotated[int | None, typer.Option("--lora-r", help="LoRA rank." + _vd("lora_r"))]
LoraAlphaOpt = Annotated[
    float | None, typer.Option("--lora-alpha", help="LoRA alpha." + _vd("lora_alpha"))
]
LoraDropoutOpt = Annotated[
    float | None, typer.Option("--lora-dropout", help="LoRA dropout." + _vd("lora_dropout"))
]
LoraTargetsOpt = Annotated[
    str | None,
    typer.Option(
        "--lora-targets",
        help="Comma-separated module names, a regex, or 'language' (the language model only)."
        + _vd("lora_targets"),
    ),
]
ValueInputOpt = Annotated[
    str | None,
    typer.Option(
        "--value-input",
        help="What the value head reads: 'last' (the state prompt's last token), 'mean' (mean "
        "over the state prompt's tokens) or 'last+mean'." + _vd("value_input"),
    ),
]
DetachValueOpt = Annotated[
    bool | None,
    typer.Option(
        "--detach-value/--no-detach-value",
        help="Keep the value loss out of the LoRA adapters (only the policy loss trains "
        "them)." + _vd("detach_value"),
    ),
]
NoImageOpt = Annotated[bool, typer.Option("--no-image", help="Ablation: leave the image out.")]
NoTextOpt = Annotated[bool, typer.Option("--no-text", help="Ablation: leave the description out.")]
StateTemplateOpt = Annotated[
    str | None,
    typer.Option("--state-template", help="State prompt with one {} for the description."),
]
ActionTemplateOpt = Annotated[
    str | None,
    typer.Option("--action-template", help="Action prompt with one {} for the action's text."),
]
TrustRemoteCodeOpt = Annotated[
    bool, typer.Option("--trust-remote-code", help="Allow the model repo's own Python code.")
]
DryRunOpt = Annotated[
    bool,
    typer.Option(
        "--dry-run",
        help="Print the model family, parameter counts and weight memory, then exit "
        "(works on a directory holding only config.json).",
    ),
]
EpisodesOpt = Annotated[int, typer.Option("--episodes", help="Evaluation episodes.")]
GreedyOpt = Annotated[bool, typer.Option("--greedy", help="Take the most likely action.")]
HtmlOpt = Annotated[
    Path | None,
    typer.Option(
        "--html",
        help="Write one self-contained HTML page of the episodes, step by step: the image "
        "(also as the model received it), description, prompt, action probabilities "
        "(log-likelihoods for a VLM), value, reward. Arrow keys move between steps.",
    ),
]


def vlm_options(
    model: str | None,
    scoring: str,
    action_norm: str,
    dtype: str,
    device: str,
    quantize: str,
    lora_r: int,
    lora_alpha: float,
    lora_dropout: float,
    lora_targets: str,
    no_image: bool,
    no_text: bool,
    state_template: str | None,
    action_template: str | None,
    trust_remote_code: bool,
    value_input: str | None = None,
    detach_value: bool | None = None,
) -> dict[str, Any]:
    """CLI values -> VLMConfig fields (None means: keep the config's default)."""
    opts: dict[str, Any] = {
        "model": model,
        "scoring": scoring,
        "action_norm": action_norm,
        "dtype": dtype,
        "device": device,
        "quantize": quantize,
        "lora_r": lora_r,
        "lora_alpha": lora_alpha,
        "lora_dropout": lora_dropout,
        "lora_targets": lora_targets,
        "use_image": not no_image,
        "use_text": not no_text,
        "state_template": state_template,
        "action_template": action_template,
        "trust_remote_code": trust_remote_code,
        "value_input": value_input,
        "detach_value": detach_value,
    }
    return {k: v for k, v in opts.items() if v is not None}


def print_stats(console: Any, row: dict[str, Any], title: str) -> None:
    """The results table zeroshot and eval print."""
    from rich.table import Table

    table = Table(title=title, title_justify="left")
    for col in ("episodes", "mean return", "success rate", "mean length", "95% CI"):
        table.add_column(col, justify="right")
    table.add_row(
        str(row["episodes"]),
        f"{row['mean_return']:.3f} ± {row['std_return']:.3f}",
        f"{row['success_rate']:.0%}",
        f"{row['mean_length']:.1f}",
        f"[{row['ci95_low']:.3f}, {row['ci95_high']:.3f}]",
    )
    console.print(table)


def run_episodes(
    agent: Any, env: str, episodes: int, seed: int, greedy: bool, env_opts: dict, quiet: bool,
    record: int = 0,
) -> Any:
    """evaluate() with a rich progress bar (none with ``quiet``); ``record``: see evaluate()."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from vlmagent.evaluate import evaluate

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("mean return {task.fields[mean]}"),
        TimeElapsedColumn(),
        disable=quiet,
        transient=True,
    ) as progress:
        task = progress.add_task(f"{env}", total=episodes, mean="-")
        total = [0.0]

        def on_episode(done: int, ret: float, length: int) -> None:
            total[0] += ret
            progress.update(task, completed=done, mean=f"{total[0] / done:.3f}")

        return evaluate(
            agent,
            env,
            episodes=episodes,
            seed=seed,
            greedy=greedy,
            env_options=env_opts,
            on_episode=on_episode,
            record=record,
        )


def _check_html(html: Path | None) -> None:
    if html is not None:
        from vlmagent.viewer import check_html_path

        check_html_path(html)


def _write_html(html: Path | None, stats: Any, policy: Any, title: str,
                row: dict[str, Any]) -> int | None:
    """The episode page of ``stats.records`` (when ``--html`` was given); its size in bytes."""
    if html is None:
        return None
    from vlmagent.viewer import result_meta, write_episode_report

    size = write_episode_report(html, stats.records, policy, title=title, meta=result_meta(row))
    row["html"] = str(html)
    return size


def _say_html(console: Any, html: Path | None, size: int | None) -> None:
    if html is not None and size is not None:
        console.print(f"html: {html} ({size / 1e6:.2f} MB)", highlight=False)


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
def zeroshot(
    env: EnvOpt = "fetch",
    agent: Annotated[
        str, typer.Option("--agent", help="vlm (the untrained model) or random.")
    ] = "vlm",
    model: ModelOpt = None,
    episodes: EpisodesOpt = 20,
    seed: SeedOpt = 0,
    greedy: GreedyOpt = False,
    json_: JsonOpt = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Result folder (default: runs/zeroshot/ENV-AGENT-seedS)."),
    ] = None,
    dry_run: DryRunOpt = False,
    scoring: ScoringOpt = "prefix",
    action_norm: ActionNormOpt = "sum",
    dtype: DtypeOpt = "auto",
    device: DeviceOpt = "auto",
    quantize: QuantizeOpt = "auto",
    lora_r: LoraROpt = None,
    lora_alpha: LoraAlphaOpt = None,
    lora_dropout: LoraDropoutOpt = None,
    lora_targets: LoraTargetsOpt = None,
    value_input: ValueInputOpt = None,
    detach_value: DetachValueOpt = None,
    no_image: NoImageOpt = False,
    no_text: NoTextOpt = False,
    state_template: StateTemplateOpt = None,
    action_template: ActionTemplateOpt = None,
    trust_remote_code: TrustRemoteCodeOpt = False,
    image_size: ImageSizeOpt = 224,
    fov: FovOpt = 1,
    actions: ActionsOpt = "macro",
    html: HtmlOpt = None,
) -> None:
    """Evaluate the untrained VLM (no PPO) or the random agent on fixed evaluation seeds."""
    from vlmagent.envs import resolve

    if episodes < 1:
        raise VlmAgentError(f"--episodes must be >= 1, not {episodes}")
    _check_html(html)
    if agent not in ("vlm", "random"):
        raise VlmAgentError(f"--agent must be 'vlm' or 'random' for zeroshot, not {agent!r}")
    _, env = resolve(env)
    env_opts = env_options(image_size, fov, actions)
    opts = {}
    if agent == "vlm":
        opts = vlm_options(
            model,
            scoring,
            action_norm,
            dtype,
            device,
            quantize,
            lora_r,
            lora_alpha,
            lora_dropout,
            lora_targets,
            no_image,
            no_text,
            state_template,
            action_template,
            trust_remote_code,
            value_input,
            detach_value,
        )
    if dry_run:
        if agent != "vlm":
            raise VlmAgentError("--dry-run describes a VLM; use it with --agent vlm")
        _dry_run(env, env_opts, opts, json_)
        return
    from vlmagent.agents import make_agent

    console = _console()
    with (
        console.status("loading model...", spinner="dots")
        if agent == "vlm" and not json_
        else _nullcontext()
    ):
        policy = make_agent(agent, env=env, env_options=env_opts, **opts)
    stats = run_episodes(policy, env, episodes, seed, greedy, env_opts, quiet=json_,
                         record=episodes if html else 0)
    from vlmagent import runs

    model_id = runs.agent_model(policy)
    row = runs.result_row("zeroshot", env, agent, model_id, seed, greedy, stats)
    size = _write_html(html, stats, policy, f"{env}: {agent} zero-shot", row)
    out = out or Path("runs") / "zeroshot" / f"{env.replace('/', '_')}-{agent}-seed{seed}"
    from vlmagent.fileio import write_json_atomic

    write_json_atomic(out / "result.json", row)
    if json_:
        typer.echo(json.dumps(row))
        return
    print_stats(console, row, f"{env}: {agent} zero-shot ({model_id or 'uniform'})")
    console.print(f"results: {out / 'result.json'}", highlight=False)
    _say_html(console, html, size)


def _nullcontext():
    import contextlib

    return contextlib.nullcontext()


def _dry_run(env: str, env_opts: dict[str, Any], opts: dict[str, Any], json_: bool) -> None:
    from vlmagent.agents.vlm import VLMConfig
    from vlmagent.envs import action_names
    from vlmagent.models import dry_run_report

    report = dry_run_report(VLMConfig(**opts), len(action_names(env, **env_opts)))
    if json_:
        typer.echo(json.dumps(report))
        return
    _print_report(report)


# ------------------------------------------------------------------ train
def _opt(help_: str, *names: str) -> Any:
    return typer.Option(*names, help=help_, rich_help_panel="PPO (default: the preset's value)")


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
def train(
    env: EnvOpt = "fetch",
    agent: Annotated[str, typer.Option("--agent", help="vlm (LoRA + value head) or cnn.")] = "vlm",
    model: ModelOpt = None,
    preset: Annotated[
        str, typer.Option("--preset", help="PPO settings: 'default' (CPU-sized) or 'paper'.")
    ] = "default",
    total_steps: Annotated[int | None, _opt("Env steps to train for.", "--total-steps")] = None,
    seed: Annotated[
        int | None, _opt("Seed of weights, env resets and sampling.", "--seed", "-s")
    ] = None,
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
    num_envs: Annotated[int | None, _opt("Parallel envs per process.", "--num-envs")] = None,
    num_steps: Annotated[int | None, _opt("Steps per env per rollout.", "--num-steps")] = None,
    gamma: Annotated[float | None, _opt("Discount factor.", "--gamma")] = None,
    gae_lambda: Annotated[float | None, _opt("GAE lambda.", "--gae-lambda")] = None,
    bootstrap_truncation: Annotated[
        bool | None,
        _opt("Bootstrap time-limit truncations from the final observation's value (SB3) "
             "instead of ending the return (a timeout fails these tasks).",
             "--bootstrap-truncation/--no-bootstrap-truncation"),
    ] = None,
    clip_coef: Annotated[
        float | None, _opt("Surrogate and value clipping range.", "--clip-coef")
    ] = None,
    clip_vloss: Annotated[
        bool | None, _opt("Clip the value loss.", "--clip-vloss/--no-clip-vloss")
    ] = None,
    update_epochs: Annotated[
        int | None, _opt("Passes over each rollout.", "--update-epochs")
    ] = None,
    num_minibatches: Annotated[
        int | None, _opt("Minibatches per epoch.", "--num-minibatches")
    ] = None,
    grad_accum: Annotated[
        int | None, _opt("Minibatches averaged into one optimizer step.", "--grad-accum")
    ] = None,
    ent_coef: Annotated[float | None, _opt("Entropy bonus weight.", "--ent-coef")] = None,
    vf_coef: Annotated[float | None, _opt("Value loss weight.", "--vf-coef")] = None,
    max_grad_norm: Annotated[float | None, _opt("Gradient norm clip.", "--max-grad-norm")] = None,
    clip_per_group: Annotated[
        bool | None,
        _opt("Clip the policy's and the value head's gradient norms separately.",
             "--clip-per-group/--no-clip-per-group"),
    ] = None,
    adam_eps: Annotated[float | None, _opt("Adam epsilon.", "--adam-eps")] = None,
    target_kl: Annotated[
        float | None, _opt("Stop an update's epochs above this KL.", "--target-kl")
    ] = None,
    lr: Annotated[
        float | None, _opt("Learning rate of LoRA (VLM) / trunk+actor (CNN).", "--lr")
    ] = None,
    value_lr: Annotated[
        float | None, _opt("Learning rate of the value head / critic.", "--value-lr")
    ] = None,
    anneal_lr: Annotated[
        bool | None, _opt("Decay learning rates to 0.", "--anneal-lr/--no-anneal-lr")
    ] = None,
    norm_adv: Annotated[
        bool | None, _opt("Normalize advantages per minibatch.", "--norm-adv/--no-norm-adv")
    ] = None,
    norm_adv_scope: Annotated[
        str | None,
        _opt("Normalize advantages per 'minibatch' or once over the 'batch'.",
             "--norm-adv-scope"),
    ] = None,
    eval_every: Annotated[
        int | None, _opt("Evaluate on held-out seeds every N steps (0: never).", "--eval-every")
    ] = None,
    eval_episodes: Annotated[
        int | None, _opt("Episodes per periodic evaluation.", "--eval-episodes")
    ] = None,
    final_eval_episodes: Annotated[
        int | None,
        _opt("Held-out episodes comparing the final policy with the starting one (0: skip).",
             "--final-eval-episodes"),
    ] = None,
    checkpoint_every: Annotated[
        int | None,
        _opt("Save checkpoints/step-N/ every N steps (0: final only).", "--checkpoint-every"),
    ] = None,
    cnn_image_size: Annotated[
        int, typer.Option("--cnn-image-size", help="CNN: input image side.")
    ] = 64,
    scoring: ScoringOpt = "prefix",
    action_norm: ActionNormOpt = "sum",
    dtype: DtypeOpt = "auto",
    device: DeviceOpt = "auto",
    quantize: QuantizeOpt = "auto",
    lora_r: LoraROpt = None,
    lora_alpha: LoraAlphaOpt = None,
    lora_dropout: LoraDropoutOpt = None,
    lora_targets: LoraTargetsOpt = None,
    value_input: ValueInputOpt = None,
    detach_value: DetachValueOpt = None,
    no_image: NoImageOpt = False,
    no_text: NoTextOpt = False,
    state_template: StateTemplateOpt = None,
    action_template: ActionTemplateOpt = None,
    trust_remote_code: TrustRemoteCodeOpt = False,
    image_size: ImageSizeOpt = 224,
    fov: FovOpt = 1,
    actions: ActionsOpt = "macro",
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

    _check_html(html)
    if resume is not None:
        result = (
            runs.continue_training(
                resume, total_steps=total_steps, on_update=None, tensorboard=tensorboard,
                html=html,
            )
            if json_
            else _with_progress(
                lambda cb: runs.continue_training(
                    resume, total_steps=total_steps, on_update=cb, tensorboard=tensorboard,
                    html=html,
                )
            )
        )
        _finish_training(result, json_)
        return
    if agent not in ("vlm", "cnn"):
        raise VlmAgentError(f"--agent must be 'vlm' or 'cnn', not {agent!r}")
    from vlmagent.envs import resolve

    _, env = resolve(env)
    env_opts = env_options(image_size, fov, actions)
    overrides = dict(
        total_steps=total_steps,
        seed=seed,
        num_envs=num_envs,
        num_steps=num_steps,
        gamma=gamma,
        gae_lambda=gae_lambda,
        bootstrap_truncation=bootstrap_truncation,
        clip_coef=clip_coef,
        clip_vloss=clip_vloss,
        update_epochs=update_epochs,
        num_minibatches=num_minibatches,
        grad_accum=grad_accum,
        ent_coef=ent_coef,
        vf_coef=vf_coef,
        max_grad_norm=max_grad_norm,
        clip_per_group=clip_per_group,
        adam_eps=adam_eps,
        target_kl=target_kl,
        lr=lr,
        value_lr=value_lr,
        anneal_lr=anneal_lr,
        norm_adv=norm_adv,
        norm_adv_scope=norm_adv_scope,
        eval_every=eval_every,
        eval_episodes=eval_episodes,
        final_eval_episodes=final_eval_episodes,
        checkpoint_every=checkpoint_every,
    )
    config = runs.ppo_config(agent, preset, overrides)
    if html is not None and config.final_eval_episodes < 1 and not dry_run:
        raise VlmAgentError("--html shows the closing held-out evaluation: it needs "
                            "--final-eval-episodes of at least 1")
    if agent == "vlm":
        opts = vlm_options(
            model,
            scoring,
            action_norm,
            dtype,
            device,
            quantize,
            lora_r,
            lora_alpha,
            lora_dropout,
            lora_targets,
            no_image,
            no_text,
            state_template,
            action_template,
            trust_remote_code,
            value_input,
            detach_value,
        )
        opts = runs.agent_options(agent, preset, opts)
    else:
        opts = {"image_size": cnn_image_size}
    if dry_run:
        if agent == "vlm":
            _dry_run(env, env_opts, opts, json_)
        else:
            policy = runs.build_agent(agent, env, env_opts, opts, config.seed)
            n = sum(p.numel() for p in policy.parameters())
            report = {
                "family": "cnn",
                "total_params": n,
                "trainable_params": n,
                "lora_params": 0,
                "value_head_params": policy.critic.weight.numel() + 1,
                "weight_bytes": 4 * n,
            }
            typer.echo(json.dumps(report)) if json_ else _print_report(report)
        return
    out = out or runs.fresh_run_dir(
        Path("runs") / "train", f"{env.replace('/', '_')}-{agent}-seed{config.seed}"
    )

    def start(cb: Any) -> Any:
        return runs.start_training(
            agent,
            env,
            config,
            out,
            env_options=env_opts,
            agent_options=opts,
            on_update=cb,
            tensorboard=tensorboard,
            html=html,
        )

    result = start(None) if json_ else _with_progress(start)
    _finish_training(result, json_)


def _with_progress(run: Callable[[Any], Any]) -> Any:
    """Run ``run(on_update)`` under a rich progress bar fed by the trainer's updates.

    The bar appears with the first update, so errors while loading print alone.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    progress = Progress(
        TextColumn("[bold]training"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(
            "{task.fields[sps]} steps/s  return {task.fields[ret]}  success {task.fields[succ]}"
        ),
        TimeElapsedColumn(),
        console=_console(),
    )
    task: list[Any] = []

    def fmt(v: Any, spec: str) -> str:
        return "-" if v is None else format(v, spec)

    def on_update(m: dict[str, Any]) -> None:
        if not task:
            progress.start()
            task.append(progress.add_task("train", total=m["total_steps"], sps="-", ret="-",
                                          succ="-"))
        progress.update(
            task[0],
            completed=m["global_step"],
            total=m["total_steps"],
            sps=fmt(m.get("sps"), ".0f"),
            ret=fmt(m.get("mean_return"), ".3f"),
            succ=fmt(m.get("success_rate"), ".0%"),
        )

    try:
        return run(on_update)
    finally:
        progress.stop()


def _finish_training(result: Any, json_: bool) -> None:
    import os

    if int(os.environ.get("RANK", "0")) != 0:  # accelerate/torchrun: the main process reports
        raise typer.Exit(130 if result.interrupted else 0)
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
    if result.interrupted:
        raise typer.Exit(130)


def _print_report(report: dict[str, Any]) -> None:
    from rich.table import Table

    table = Table(title="dry run", show_header=False, title_justify="left")
    for k, v in report.items():
        table.add_row(k, f"{v:,}" if isinstance(v, int) else str(v))
    _console().print(table)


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
    checkpoint: Annotated[
        Path,
        typer.Option(
            "--checkpoint", "-c", help="A checkpoint folder, or a run folder (its latest)."
        ),
    ],
    episodes: EpisodesOpt = 20,
    seed: SeedOpt = 0,
    greedy: GreedyOpt = False,
    gif: Annotated[
        Path | None,
        typer.Option(
            "--gif", help="Write an animated GIF of one episode with the action probabilities."
        ),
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
    console = _console()
    with console.status("loading checkpoint...", spinner="dots") if not json_ else _nullcontext():
        policy, info = runs.load_for_eval(checkpoint)
    env, env_opts = info["env"], dict(info.get("env_options") or {})
    stats = run_episodes(policy, env, episodes, seed, greedy, env_opts, quiet=json_,
                         record=episodes if html else 0)
    row = runs.result_row(
        "eval",
        env,
        policy.kind,
        runs.agent_model(policy),
        seed,
        greedy,
        stats,
        checkpoint=str(Path(checkpoint).resolve()),
        global_step=info.get("global_step"),
    )
    if gif is not None:
        from vlmagent.gif import record_gif

        record_gif(policy, env, gif, seed=seed, greedy=greedy, env_options=env_opts)
        row["gif"] = str(gif)
    size = _write_html(html, stats, policy,
                       f"{env}: {policy.kind} checkpoint at step {info.get('global_step')}", row)
    out = out or Path("runs") / "eval" / f"{env.replace('/', '_')}-{policy.kind}-seed{seed}"
    from vlmagent.fileio import write_json_atomic

    write_json_atomic(out / "result.json", row)
    if json_:
        typer.echo(json.dumps(row))
        return
    print_stats(console, row, f"{env}: {policy.kind} checkpoint at step {info.get('global_step')}")
    console.print(f"results: {out / 'result.json'}", highlight=False)
    if gif is not None:
        console.print(f"gif: {gif}", highlight=False)
    _say_html(console, html, size)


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
def compare(
    run_dirs: Annotated[
        list[Path] | None,
        typer.Argument(
            help="Run folders (train runs, zeroshot/eval results), searched at any depth."
        ),
    ] = None,
    env: Annotated[
        list[str] | None,
        typer.Option("--env", "-e", help="Run the grid on this env (repeat for several)."),
    ] = None,
    agents: Annotated[
        str, typer.Option("--agents", help="Grid agents, comma-separated: vlm,zeroshot,cnn,random.")
    ] = "vlm,zeroshot,cnn,random",
    seeds: Annotated[int, typer.Option("--seeds", help="Grid seeds per (env, agent).")] = 3,
    total_steps: Annotated[
        int, typer.Option("--total-steps", help="Grid: env steps per PPO run.")
    ] = 4096,
    model: ModelOpt = None,
    episodes: Annotated[
        int, typer.Option("--episodes", help="Grid: episodes per zero-shot/random seed.")
    ] = 20,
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
    image_size: ImageSizeOpt = 224,
    html: Annotated[
        Path | None,
        typer.Option(
            "--html",
            help="Also write the figure, the tables and the findings as one self-contained "
            "HTML page.",
        ),
    ] = None,
) -> None:
    """The paper's Figure 2: return vs env steps per env and agent, mean +- std over seeds."""
    from vlmagent import compare as cmp

    _check_html(html)
    if env:
        grid_dir = out or Path("runs") / "compare"
        png = grid_dir / "compare.png"
        _run_grid(
            grid_dir,
            env,
            [a.strip() for a in agents.split(",") if a.strip()],
            seeds,
            total_steps,
            model,
            episodes,
            {"image_size": image_size},
            quiet=json_,
        )
        paths = [grid_dir] + list(run_dirs or [])
    else:
        if not run_dirs:
            raise VlmAgentError("give run folders to compare, or --env to run the grid")
        png = out or Path("runs") / "compare.png"
        paths = list(run_dirs)
    result = cmp.compare(paths, png, smooth=smooth, source=source)
    size = None
    if html is not None:
        from vlmagent.viewer import write_compare_report

        size = write_compare_report(html, result)
        result["html"] = str(html)
    if json_:
        typer.echo(json.dumps(result))
        return
    console = _console()
    for table in cmp.render_tables(result["table"]):
        console.print(table)
    if result["findings"]:
        console.print(cmp.render_findings(result["findings"]))
    console.print(f"figure: {result['png']}", highlight=False)
    if result["findings"]:
        folder = Path(result["png"]).parent
        console.print(f"findings: {folder / 'findings.md'}, {folder / 'findings.json'}",
                      highlight=False)
    _say_html(console, html, size)


def _run_grid(
    grid_dir: Path,
    envs: list[str],
    agents: list[str],
    seeds: int,
    total_steps: int,
    model: str | None,
    episodes: int,
    env_opts: dict[str, Any],
    quiet: bool,
) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from vlmagent import grid

    cells = grid.plan(grid_dir, envs, agents, seeds)
    todo = [c for c in cells if c.state() != "done"]
    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_console(),
        disable=quiet,
    ) as progress:
        overall = progress.add_task(
            f"grid ({len(cells) - len(todo)} of {len(cells)} done)",
            total=len(cells),
            completed=len(cells) - len(todo),
        )
        for cell in todo:
            label = f"{cell.env} {cell.agent} seed {cell.seed}"
            unit = total_steps if cell.trains else episodes
            task = progress.add_task(label, total=unit)

            def on_update(m: dict[str, Any], task: Any = task) -> None:
                progress.update(task, completed=m["global_step"], total=m["total_steps"])

            def on_episode(done: int, ret: float, length: int, task: Any = task) -> None:
                progress.update(task, completed=done, total=episodes)

            result = grid.run_cell(
                cell,
                total_steps=total_steps,
                episodes=episodes,
                model=model,
                env_options=env_opts,
                on_update=on_update,
                on_episode=on_episode,
            )
            if getattr(result, "interrupted", False):  # Ctrl-C: saved; rerun to continue
                progress.stop()
                typer.echo(f"{result.message}\ngrid stopped; run the same command to continue")
                raise typer.Exit(130)
            progress.remove_task(task)
            progress.advance(overall)


def _stop_on_sigterm() -> None:
    """SIGTERM (``kill``, a cluster scheduler's preemption) stops training like Ctrl-C:
    the last finished update is checkpointed and the command exits 130."""
    import signal
    import threading

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, handler)


def main() -> None:
    """Console-script entry point."""
    _stop_on_sigterm()
    app(prog_name="vlmagent")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
