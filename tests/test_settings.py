"""Settings declared once: the CLI's options are generated from the config dataclasses."""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from vlmagent.agents.config import CNNConfig, VLMConfig
from vlmagent.cli import app
from vlmagent.envs.config import EnvConfig
from vlmagent.ppo.config import PPOConfig, preset
from vlmagent.settings import OptionGroup, cli, field_docs, section, with_options

runner = CliRunner()


@dataclass(frozen=True)
class Toy:
    """A config that is not the project's: a new field must become an option."""

    rate: float = 0.5
    """How fast."""
    steps: int = field(default=3, metadata=cli("--steps", "-n"))
    """How many."""
    loud: bool = False
    """Shout."""
    use_colour: bool = field(default=True, metadata=cli("--no-colour", invert=True))
    """In colour."""
    allow: bool = field(default=False, metadata=cli(flag=True))
    """Allow it."""
    limit: int | None = None
    """An optional limit."""


def toy_app(seen: list[dict[str, Any]]) -> typer.Typer:
    toy_cli = typer.Typer()

    @toy_cli.command()
    @with_options(OptionGroup("toy", Toy))
    def run(toy: dict[str, Any], name: str = "x") -> None:
        seen.append({"name": name, **toy})

    return toy_cli


def test_every_field_becomes_an_option_and_only_given_ones_arrive() -> None:
    seen: list[dict[str, Any]] = []
    toy = toy_app(seen)
    res = runner.invoke(toy, ["--help"])
    assert res.exit_code == 0
    for name in ("--rate", "--steps", "--loud", "--no-loud", "--no-colour", "--allow",
                 "--limit", "How fast.", "(default 0.5)"):
        assert name in res.output, name
    assert "--no-allow" not in res.output and "--use-colour" not in res.output
    assert runner.invoke(toy, []).exit_code == 0
    assert seen[-1] == {"name": "x"}  # nothing given: the dataclass's defaults stay its own
    res = runner.invoke(toy, ["--rate", "2", "-n", "7", "--no-loud", "--no-colour", "--allow",
                              "--limit", "4", "--name", "y"])
    assert res.exit_code == 0, res.output
    assert seen[-1] == {"name": "y", "rate": 2.0, "steps": 7, "loud": False,
                        "use_colour": False, "allow": True, "limit": 4}
    assert Toy(**{k: v for k, v in seen[-1].items() if k != "name"}).limit == 4


def test_field_docs_are_the_help() -> None:
    assert field_docs(Toy) == {"rate": "How fast.", "steps": "How many.", "loud": "Shout.",
                               "use_colour": "In colour.", "allow": "Allow it.",
                               "limit": "An optional limit."}
    for cls in (PPOConfig, VLMConfig, CNNConfig, EnvConfig):
        assert set(field_docs(cls)) == {f.name for f in dataclasses.fields(cls)}, cls


@section("speed")
@dataclass(frozen=True)
class Speed:
    rate: float = 0.5
    """How fast."""
    burst: bool = False
    """Sprint."""


@section("size")
@dataclass(frozen=True)
class Size:
    width: int = 3
    """How wide."""


@dataclass(frozen=True)
class Composed(Size, Speed):
    """Sections composed by inheritance: flat fields, help from the declaring class."""


@dataclass(frozen=True)
class Sprinter(Speed):
    burst: bool = True
    """Sprint by default."""


@dataclass(frozen=True)
class Unsectioned(Composed):
    extra: int = 0
    """Declared in a class without a section."""


def _panels(group: OptionGroup) -> dict[str, str | None]:
    return {p.name: typing.get_args(p.annotation)[1].rich_help_panel
            for p in group.parameters()}


def test_inherited_fields_keep_their_docs_and_their_sections_panels() -> None:
    assert [f.name for f in dataclasses.fields(Composed)] == ["rate", "burst", "width"]
    assert field_docs(Composed) == {"rate": "How fast.", "burst": "Sprint.", "width": "How wide."}
    assert field_docs(Sprinter) == {"rate": "How fast.", "burst": "Sprint by default."}
    # One panel for the whole group unless it asks for the sections ...
    assert set(_panels(OptionGroup("c", Composed, panel="Toy")).values()) == {"Toy"}
    # ... and then each field's panel is the section of the class that declares it.
    assert _panels(OptionGroup("c", Composed, panel="Toy: {section}")) == {
        "rate": "Toy: speed", "burst": "Toy: speed", "width": "Toy: size"}
    with pytest.raises(TypeError, match="Unsectioned, which declares Unsectioned.extra, "
                                        "names no section"):
        OptionGroup("u", Unsectioned, panel="Toy: {section}").parameters()
    seen: list[dict[str, Any]] = []
    toy_cli = typer.Typer()

    @toy_cli.command()
    @with_options(OptionGroup("c", Composed, panel="Toy: {section}"))
    def run(c: dict[str, Any]) -> None:
        seen.append(c)

    res = runner.invoke(toy_cli, ["--help"], env={"COLUMNS": "120"})
    assert res.exit_code == 0
    assert "Toy: speed" in res.output and "Toy: size" in res.output
    assert res.output.index("--burst") < res.output.index("Toy: size") < res.output.index(
        "--width")
    assert runner.invoke(toy_cli, ["--width", "5", "--no-burst"]).exit_code == 0
    assert seen == [{"burst": False, "width": 5}]


def test_every_ppo_setting_sits_in_a_section() -> None:
    """So ``panel="PPO: {section}"`` can show the PPO options concern by concern."""
    panels = _panels(OptionGroup("ppo", PPOConfig, panel="PPO: {section}"))
    assert set(panels) == {f.name for f in dataclasses.fields(PPOConfig)}
    assert list(dict.fromkeys(panels.values())) == [
        "PPO: rollout", "PPO: advantages", "PPO: loss", "PPO: optimization",
        "PPO: evaluation", "PPO: checkpoints"]
    assert (panels["seed"], panels["lr"], panels["checkpoint_every"]) == (
        "PPO: rollout", "PPO: optimization", "PPO: checkpoints")


def test_train_has_an_option_for_every_setting() -> None:
    res = runner.invoke(app, ["train", "--help"], env={"COLUMNS": "250"})
    assert res.exit_code == 0
    for cls, prefix in ((PPOConfig, ""), (VLMConfig, ""), (CNNConfig, "cnn-"), (EnvConfig, "")):
        for f in dataclasses.fields(cls):
            spelled = f.metadata.get("cli")
            names = spelled.names if spelled and spelled.names else (
                f"--{prefix}{f.name.replace('_', '-')}",)
            if f.name in ("use_image", "use_text"):
                names = (f"--no-{f.name[4:]}",)
            for name in names:
                assert name in res.output, (cls.__name__, f.name, name)


def test_unset_ppo_options_keep_the_presets_values(tmp_path) -> None:
    out = tmp_path / "run"
    res = runner.invoke(app, ["train", "--env", "frozenlake", "--agent", "cnn", "--preset", "paper",
                              "--cnn-image-size", "40", "--image-size", "48", "--num-envs", "2",
                              "--num-steps", "16", "--num-minibatches", "4", "--total-steps",
                              "32", "--final-eval-episodes", "0", "--kl-coef", "0.1",
                              "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    config = json.loads((out / "config.json").read_text())
    given = {"num_envs": 2, "num_steps": 16, "num_minibatches": 4, "total_steps": 32,
             "final_eval_episodes": 0, "kl_coef": 0.1}
    assert config["ppo"] == {**preset("paper", "cnn").to_dict(), **given}
    assert config["agent"]["image_size"] == 40 and config["agent"]["hidden_size"] == 512
    assert config["env_options"] == {**EnvConfig(image_size=48).to_options()}
