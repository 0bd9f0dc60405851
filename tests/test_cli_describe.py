"""`vlmagent describe` through the CLI, and the CLI's error contract."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from PIL import Image
from typer.testing import CliRunner

from vlmagent.cli import app

runner = CliRunner()


def test_describe_prints_the_description() -> None:
    res = runner.invoke(app, ["describe", "--env", "frozenlake", "--seed", "0"])
    assert res.exit_code == 0, res.output
    assert "I took action noop." in res.output
    assert "- the goal 14 steps to my south-east" in res.output


def test_describe_json_steps_and_render(tmp_path) -> None:
    res = runner.invoke(
        app,
        [
            "describe",
            "--env",
            "fetch",
            "--steps",
            "3",
            "--render",
            "--out",
            str(tmp_path),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    recs = [json.loads(line) for line in res.output.splitlines()]
    assert [r["step"] for r in recs[:4]] == [0, 1, 2, 3]
    keys = {
        "env",
        "seed",
        "step",
        "action",
        "reward",
        "terminated",
        "truncated",
        "text",
        "actions",
        "image",
    }
    assert all(set(r) == keys for r in recs)
    assert recs[0]["action"] is None and recs[1]["action"] in recs[1]["actions"]
    for r in recs:
        with Image.open(r["image"]) as im:
            assert im.size == (224, 224)
    # The JSON text is the env's description for that seed.
    from vlmagent.envs import make_env

    assert recs[0]["text"] == make_env("fetch", image_size=32).reset(seed=0)[0]["text"]


def test_describe_steps_show_actions_and_rewards() -> None:
    res = runner.invoke(
        app, ["describe", "--env", "gotoredballgrey", "--steps", "2", "--seed", "4"]
    )
    assert res.exit_code == 0
    assert "step 1: " in res.output and "reward" in res.output


def test_unknown_env_is_one_line_exit_2() -> None:
    res = runner.invoke(app, ["describe", "--env", "nope"])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "unknown env 'nope'" in lines[0] and "frozenlake" in lines[0]
    assert "Traceback" not in res.output


def test_every_command_help_shows_examples() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    commands = [c.name or c.callback.__name__ for c in app.registered_commands]
    for name in commands:
        sub = runner.invoke(app, [name, "--help"])
        assert sub.exit_code == 0
        assert "Examples" in sub.output and f"vlmagent {name}" in sub.output, name


def test_python_dash_m_and_light_startup() -> None:
    code = (
        "import sys; from vlmagent.cli import app; "
        "heavy = [m for m in ('torch', 'transformers', 'peft', 'bitsandbytes') if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
    res = subprocess.run(
        [sys.executable, "-m", "vlmagent", "--version"], capture_output=True, text=True
    )
    assert res.returncode == 0 and res.stdout.startswith("vlmagent ")


@pytest.mark.parametrize(("args", "message"), [
    (["--env", "frozenlake", "--fov", "-1"], "--fov must be 0 or more steps, not -1"),
    (["--env", "frozenlake", "--size", "1"], "--size must be at least 2"),
    (["--env", "fetch", "--max-steps", "0"], "--max-steps must be at least 1"),
])
def test_impossible_env_options_are_one_line_exit_2(args, message) -> None:
    res = runner.invoke(app, ["describe", *args])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in res.output
