"""evaluate(): fixed seeds, determinism, RNG isolation, statistics; zeroshot through the CLI."""

from __future__ import annotations

import json
import math

import pytest
import torch
from typer.testing import CliRunner

from vlmagent.agents import make_agent
from vlmagent.cli import app
from vlmagent.evaluate import EVAL_SEED_BASE, EpisodeStats, eval_seeds, evaluate


def test_stats_against_hand_computed_values() -> None:
    s = EpisodeStats(returns=[1.0, 0.0, 0.5, 0.0], lengths=[3, 10, 5, 2])
    assert s.mean_return == 0.375
    assert s.std_return == pytest.approx(math.sqrt((0.625**2 + 0.375**2 + 0.125**2 + 0.375**2) / 4))
    assert s.success_rate == 0.5
    assert s.mean_length == 5.0
    sample_std = math.sqrt((0.625**2 + 0.375**2 + 0.125**2 + 0.375**2) / 3)
    lo, hi = s.ci95
    assert hi - 0.375 == pytest.approx(1.96 * sample_std / 2)
    assert 0.375 - lo == pytest.approx(1.96 * sample_std / 2)
    assert EpisodeStats.from_dict(s.to_dict()).returns == s.returns


def test_eval_seeds_are_fixed_and_disjoint_from_training() -> None:
    assert eval_seeds(0, 3) == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1, EVAL_SEED_BASE + 2]
    assert set(eval_seeds(1, 50)).isdisjoint(eval_seeds(0, 50))
    assert min(eval_seeds(0, 1)) > 1_000_000


def test_evaluate_is_deterministic_and_leaves_the_rng_alone() -> None:
    agent = make_agent("random", env="gotoredballgrey")
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = evaluate(agent, "gotoredballgrey", episodes=6, seed=0, env_options={"image_size": 32})
    assert torch.equal(before, torch.get_rng_state())
    b = evaluate(
        agent, "gotoredballgrey", episodes=6, seed=0, env_options={"image_size": 32}, num_envs=1
    )
    assert a.returns == b.returns and a.lengths == b.lengths  # batching does not change results
    c = evaluate(agent, "gotoredballgrey", episodes=6, seed=1, env_options={"image_size": 32})
    assert c.seeds != a.seeds


def test_evaluate_reports_episodes_in_seed_order_and_env_outcomes() -> None:
    from vlmagent.envs import make_env

    agent = make_agent("random", env="frozenlake")
    stats = evaluate(agent, "frozenlake", episodes=5, seed=3, env_options={"image_size": 32})
    assert stats.seeds == eval_seeds(3, 5)
    assert all(1 <= n <= 100 for n in stats.lengths)
    assert all(r in (0.0, 1.0) for r in stats.returns)
    env = make_env("frozenlake", image_size=32)
    env.reset(seed=stats.seeds[0])  # the seeds name real, reproducible layouts
    assert env.unwrapped.desc[7, 7] == b"G"


def test_greedy_random_agent_always_takes_the_first_action() -> None:
    agent = make_agent("random", env="frozenlake")
    stats = evaluate(
        agent, "frozenlake", episodes=2, seed=0, greedy=True, env_options={"image_size": 32}
    )
    # "move west" from the top-left corner never moves: every episode runs to the time limit.
    assert stats.lengths == [100, 100] and stats.returns == [0.0, 0.0]


def test_zeroshot_random_cli_json_and_result_file(tmp_path) -> None:
    out = tmp_path / "res"
    res = CliRunner().invoke(
        app,
        [
            "zeroshot",
            "--env",
            "fetch",
            "--agent",
            "random",
            "--episodes",
            "4",
            "--json",
            "--image-size",
            "32",
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    row = json.loads(res.output)
    for key in (
        "env",
        "agent",
        "model",
        "episodes",
        "mean_return",
        "std_return",
        "success_rate",
        "mean_length",
        "returns",
    ):
        assert key in row
    assert row["env"] == "fetch" and row["agent"] == "random" and row["episodes"] == 4
    assert json.loads((out / "result.json").read_text()) == row
    expected = evaluate(
        make_agent("random", env="fetch"),
        "fetch",
        episodes=4,
        seed=0,
        env_options={"image_size": 32},
    )
    assert row["returns"] == expected.returns


@pytest.mark.parametrize(
    "args,msg",
    [
        (["--agent", "cnn"], "--agent must be"),
        (["--episodes", "0"], "--episodes must be"),
        (["--env", "nope"], "unknown env"),
        (["--agent", "random", "--dry-run"], "--dry-run"),
    ],
)
def test_zeroshot_bad_inputs(args, msg) -> None:
    res = CliRunner().invoke(app, ["zeroshot", *args])
    assert res.exit_code == 2
    assert msg in res.output and "Traceback" not in res.output


@pytest.mark.slow
def test_zeroshot_vlm_through_the_cli(tmp_path, tiny_idefics_dir) -> None:
    out = tmp_path / "zs"
    res = CliRunner().invoke(
        app, ["zeroshot", "--env", "frozenlake", "--model", str(tiny_idefics_dir), "--episodes",
              "2", "--json", "--image-size", "32", "--out", str(out), "--greedy"]
    )
    assert res.exit_code == 0, res.output
    row = json.loads(res.output.strip().splitlines()[-1])
    assert row["agent"] == "vlm" and row["kind"] == "zeroshot" and row["greedy"] is True
    assert row["model"] == str(tiny_idefics_dir.resolve())
    # Greedy zero-shot equals the untrained agent evaluated directly.
    agent = make_agent("vlm", env="frozenlake", env_options={"image_size": 32},
                       model=str(tiny_idefics_dir))
    stats = evaluate(agent, "frozenlake", episodes=2, seed=0, greedy=True,
                     env_options={"image_size": 32})
    assert row["returns"] == stats.returns and row["lengths"] == stats.lengths


def test_zeroshot_dry_run_through_the_cli(tmp_path, tiny_idefics_dir) -> None:
    only = tmp_path / "cfg"
    only.mkdir()
    (only / "config.json").write_text((tiny_idefics_dir / "config.json").read_text())
    res = CliRunner().invoke(app, ["zeroshot", "--env", "fetch", "--model", str(only),
                                   "--dry-run", "--json", "--lora-r", "8"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.output)
    assert report["family"] == "idefics"
    assert report["trainable_params"] == report["lora_params"] + report["value_head_params"]
    assert report["total_params"] > report["trainable_params"] > 0
    text = CliRunner().invoke(app, ["zeroshot", "--env", "fetch", "--model", str(only),
                                    "--dry-run"])
    assert text.exit_code == 0 and "lora_params" in text.output
