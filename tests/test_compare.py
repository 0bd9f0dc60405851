"""compare: synthetic run dirs with hand-computed curves, table rows, plot panels and errors."""

from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from vlmagent.compare import (
    common_grid,
    compare,
    group_runs,
    load_runs,
    make_figure,
    plot,
    render_tables,
    smooth_curve,
    summary_table,
)
from vlmagent.errors import VlmAgentError

SQRT_02_3 = math.sqrt(0.02 / 3)  # std of three values spaced 0.1 apart


def write_train(root: Path, name: str, env: str, kind: str, seed: int,
                points: list[tuple[int, float | None, float | None]],
                evals: list[tuple[int, float]] | None = None, model: str | None = None) -> Path:
    run = root / name
    run.mkdir(parents=True)
    config = {"env": env, "agent": {"kind": kind, "lora_rank": 8}, "seed": seed,
              "ppo": {"num_envs": 4}, "model": model}
    (run / "config.json").write_text(json.dumps(config))
    lines = [json.dumps({"global_step": s, "episodes": 3, "mean_return": r, "std_return": 0.1,
                         "success_rate": sr, "mean_length": 7.0, "policy_loss": -0.01})
             for s, r, sr in points]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if evals is not None:
        (run / "eval.jsonl").write_text("".join(
            json.dumps({"global_step": s, "mean_return": r, "std_return": 0.0,
                        "success_rate": r}) + "\n" for s, r in evals))
    return run


def write_result(root: Path, name: str, env: str, agent: str, seed: int, mean: float,
                 std: float | None, success: float, returns: list[float] | None = None,
                 kind: str = "zeroshot", model: str | None = "tiny-idefics") -> Path:
    run = root / name
    run.mkdir(parents=True)
    result = {"env": env, "agent": agent, "model": model, "episodes": 4, "mean_return": mean,
              "std_return": std, "success_rate": success, "mean_length": 9.0,
              "returns": returns or [mean] * 4, "seed": seed, "kind": kind}
    (run / "result.json").write_text(json.dumps(result))
    return run


@pytest.fixture
def runs_root(tmp_path: Path) -> Path:
    """Two envs, nested at different depths; numbers chosen so the expectations are exact."""
    root = tmp_path / "runs"
    fl = root / "frozenlake"
    write_train(fl, "vlm/seed0", "frozenlake", "vlm", 0,
                [(100, 0.0, 0.0), (200, 0.2, 0.2), (300, 0.4, 0.4), (400, 0.6, 0.6),
                 (500, 0.8, 0.8)])
    # No episode finished at step 300: that point is skipped (null), not a zero.
    write_train(fl, "vlm/seed1", "frozenlake", "vlm", 1,
                [(100, 0.2, 0.0), (200, 0.4, 0.5), (300, None, None), (400, 0.6, 0.5),
                 (500, 1.0, 1.0)])
    # Shorter run: the common grid stops at its last step, 400.
    write_train(fl, "vlm/seed2", "frozenlake", "vlm", 2,
                [(100, 0.1, 0.0), (200, 0.3, 0.0), (300, 0.5, 1.0), (400, 0.7, 1.0)])
    write_train(fl, "cnn/seed0", "frozenlake", "cnn", 0,
                [(100, 0.0, 0.0), (200, 0.0, 0.0), (300, 0.1, 0.1), (400, 0.1, 0.1),
                 (500, 0.2, 0.2)])
    write_train(fl, "cnn/seed1", "frozenlake", "cnn", 1,
                [(100, 0.0, 0.0), (200, 0.1, 0.1), (300, 0.1, 0.1), (400, 0.2, 0.2),
                 (500, 0.2, 0.2)])
    write_result(fl, "zeroshot/s0", "frozenlake", "vlm", 0, 0.3, 0.4, 0.3)
    write_result(fl, "zeroshot/s1", "frozenlake", "vlm", 1, 0.5, 0.5, 0.5)
    write_result(fl, "random/s0", "frozenlake", "random", 0, 0.05, 0.2, 0.05, model=None)
    write_train(root, "fetch-vlm-0", "fetch", "vlm", 0,
                [(50, 0.2, 0.2), (100, 0.7, 0.5), (150, 1.0, 1.0)])
    # No std_return: a single seed's band falls back to the std of its episode returns.
    write_result(root / "deep" / "er", "fetch-random", "fetch", "random", 0, 0.1, None, 0.0,
                 returns=[0.0, 0.0, 0.3, 0.1], model=None)
    return root


def by_label(groups, env):
    return {g.label: g for g in groups if g.env == env}


def rows_by(rows):
    return {(r["env"], r["label"]): r for r in rows}


# ---------------------------------------------------------------- pure helpers


@pytest.mark.parametrize(("values", "window", "expected"), [
    ([1.0, 2.0, 3.0, 4.0], 1, [1.0, 2.0, 3.0, 4.0]),
    ([1.0, 2.0, 3.0, 4.0], 2, [1.0, 1.5, 2.5, 3.5]),
    ([1.0, 2.0, 3.0, 4.0], 3, [1.0, 1.5, 2.0, 3.0]),
    ([0.0, 3.0, 6.0], 10, [0.0, 1.5, 3.0]),
], ids=["off", "w2", "w3", "window-longer-than-run"])
def test_smoothing_is_a_trailing_moving_average(values, window, expected):
    np.testing.assert_allclose(smooth_curve(np.array(values), window), expected)


def test_grid_is_union_of_steps_within_the_range_all_seeds_cover():
    grid = common_grid([np.array([100.0, 200, 300, 400]), np.array([150.0, 250, 350, 450]),
                        np.array([100.0, 200, 400])])
    # Starts at the latest first step (150), ends at the shortest run's last step (400).
    np.testing.assert_array_equal(grid, [150, 200, 250, 300, 350, 400])


# ---------------------------------------------------------------- loading


def test_load_finds_runs_at_any_depth_and_labels_them(runs_root: Path):
    runs = load_runs([runs_root])
    labels = sorted((r.env, r.label, r.seed) for r in runs)
    assert labels == [
        ("fetch", "Random", 0), ("fetch", "VLM-PPO", 0),
        ("frozenlake", "CNN-PPO", 0), ("frozenlake", "CNN-PPO", 1),
        ("frozenlake", "Random", 0),
        ("frozenlake", "VLM zero-shot", 0), ("frozenlake", "VLM zero-shot", 1),
        ("frozenlake", "VLM-PPO", 0), ("frozenlake", "VLM-PPO", 1), ("frozenlake", "VLM-PPO", 2),
    ]
    seed1 = next(r for r in runs if r.label == "VLM-PPO" and r.seed == 1)
    np.testing.assert_array_equal(seed1.metrics.steps, [100, 200, 400, 500])  # null skipped


def test_overlapping_paths_load_each_run_once(runs_root: Path):
    runs = load_runs([runs_root, runs_root / "frozenlake" / "vlm",
                      runs_root / "fetch-vlm-0" / "metrics.jsonl"])
    assert len(runs) == 10


def test_walk_skips_model_dirs_and_does_not_enter_train_runs(runs_root: Path):
    run = runs_root / "fetch-vlm-0"
    # A checkpoint inside a run may hold a HF model's own config.json (and a result).
    (run / "checkpoints" / "final").mkdir(parents=True)
    (run / "checkpoints" / "final" / "config.json").write_text('{"model_type": "idefics"}')
    (run / "checkpoints" / "final" / "metrics.jsonl").write_text("not json\n")
    model_dir = runs_root / "models" / "tiny"
    model_dir.mkdir(parents=True)
    (model_dir / "config.json").write_text('{"model_type": "llava", "hidden_size": 8}')
    assert len(load_runs([runs_root])) == 10


def test_agent_may_be_a_plain_string_and_eval_results_get_their_own_label(tmp_path: Path):
    run = tmp_path / "r"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"env": "fetch", "agent": "cnn", "seed": 3}))
    (run / "metrics.jsonl").write_text(json.dumps({"global_step": 8, "mean_return": 1.0}))
    write_result(tmp_path, "e", "fetch", "cnn", 3, 0.9, 0.1, 0.9, kind="eval", model=None)
    assert sorted(r.label for r in load_runs([tmp_path])) == ["CNN-PPO", "CNN-PPO (eval)"]


def test_different_models_are_never_averaged_together(tmp_path: Path):
    write_result(tmp_path, "a", "fetch", "vlm", 0, 0.2, 0.1, 0.2, model="org/idefics-9b")
    write_result(tmp_path, "b", "fetch", "vlm", 0, 0.6, 0.1, 0.6, model="/models/smolvlm")
    groups = by_label(group_runs(load_runs([tmp_path])), "fetch")
    assert set(groups) == {"VLM zero-shot [idefics-9b]", "VLM zero-shot [smolvlm]"}
    assert groups["VLM zero-shot [smolvlm]"].final_mean == pytest.approx(0.6)


# ---------------------------------------------------------------- curves, levels, table


def test_curves_against_hand_computed_values(runs_root: Path):
    groups = by_label(group_runs(load_runs([runs_root]), smooth=2, final_window=2), "frozenlake")
    vlm = groups["VLM-PPO"]
    np.testing.assert_array_equal(vlm.steps, [100, 200, 300, 400])
    # Smoothed (w=2) on the grid: seed0 [0, .1, .3, .5]; seed1 [.2, .3, .4 (interpolated
    # between .3 at 200 and .5 at 400), .5]; seed2 [.1, .2, .4, .6].
    np.testing.assert_allclose(vlm.mean, [0.1, 0.2, 1.1 / 3, 1.6 / 3])
    np.testing.assert_allclose(vlm.std[0], SQRT_02_3)
    np.testing.assert_allclose(vlm.std[-1], np.std([0.5, 0.5, 0.6]))
    cnn = groups["CNN-PPO"]
    np.testing.assert_array_equal(cnn.steps, [100, 200, 300, 400, 500])
    np.testing.assert_allclose(cnn.mean, [0.0, 0.025, 0.075, 0.125, 0.175])
    assert not groups["VLM zero-shot"].is_curve and not groups["Random"].is_curve


def test_summary_table_against_hand_computed_values(runs_root: Path):
    rows = rows_by(summary_table(group_runs(load_runs([runs_root]), smooth=2, final_window=2)))
    assert list(rows) == [  # envs sorted; the paper's agents in a fixed order
        ("fetch", "VLM-PPO"), ("fetch", "Random"),
        ("frozenlake", "VLM-PPO"), ("frozenlake", "VLM zero-shot"),
        ("frozenlake", "CNN-PPO"), ("frozenlake", "Random"),
    ]
    vlm = rows[("frozenlake", "VLM-PPO")]
    # Finals = mean of each seed's last 2 raw returns: .7, .8, .6 (each at its own end).
    assert vlm["final_mean"] == pytest.approx(0.7)
    assert vlm["final_std"] == pytest.approx(SQRT_02_3)
    assert vlm["success_rate"] == pytest.approx((0.7 + 0.75 + 1.0) / 3)
    # Best final in frozenlake is .7: 50% = .35 first reached at 300 (mean .367); 90% = .63
    # never (the mean curve peaks at .533 on the common grid).
    assert (vlm["steps_to_50"], vlm["steps_to_90"]) == (300, None)
    assert (vlm["seeds"], vlm["last_step"]) == (3, 400)

    zs = rows[("frozenlake", "VLM zero-shot")]
    # Two seeds: std over the seeds' means (.3, .5), not over episodes.
    assert (zs["final_mean"], zs["final_std"]) == (pytest.approx(0.4), pytest.approx(0.1))
    assert zs["success_rate"] == pytest.approx(0.4)
    assert (zs["steps_to_50"], zs["steps_to_90"], zs["last_step"]) == (0, None, None)

    cnn = rows[("frozenlake", "CNN-PPO")]
    assert (cnn["final_mean"], cnn["final_std"]) == (pytest.approx(0.175), pytest.approx(0.025))
    assert (cnn["steps_to_50"], cnn["seeds"]) == (None, 2)

    rnd = rows[("frozenlake", "Random")]
    # One seed: std over its episodes (std_return).
    assert (rnd["final_mean"], rnd["final_std"]) == (pytest.approx(0.05), pytest.approx(0.2))

    fetch = rows[("fetch", "VLM-PPO")]
    # One seed, smoothed [.2, .45, .85]; final mean(.7, 1.0) = .85: 50% = .425 at 100,
    # 90% = .765 at 150.
    assert (fetch["final_mean"], fetch["final_std"]) == (pytest.approx(0.85), 0.0)
    assert (fetch["steps_to_50"], fetch["steps_to_90"]) == (100, 150)
    fetch_rnd = rows[("fetch", "Random")]
    # No std_return: std of the returns [0, 0, .3, .1].
    assert fetch_rnd["final_std"] == pytest.approx(np.std([0.0, 0.0, 0.3, 0.1]))
    assert fetch_rnd["success_rate"] == 0.0


def test_eval_source_uses_eval_jsonl(tmp_path: Path):
    for seed, last in ((0, 0.4), (1, 0.8)):
        write_train(tmp_path, f"s{seed}", "fetch", "vlm", seed,
                    [(10, 0.0, 0.0), (20, 0.1, 0.0), (30, 0.1, 0.0)],
                    evals=[(0, 0.0), (15, 0.2), (30, last)])
    runs = load_runs([tmp_path])
    (group,) = group_runs(runs, smooth=1, final_window=1, source="eval")
    np.testing.assert_array_equal(group.steps, [0, 15, 30])
    np.testing.assert_allclose(group.mean, [0.0, 0.2, 0.6])
    assert group.final_mean == pytest.approx(0.6)
    (train_group,) = group_runs(runs, smooth=1, final_window=1)
    np.testing.assert_allclose(train_group.mean, [0.0, 0.1, 0.1])


def test_rich_tables_one_per_env(runs_root: Path):
    from rich.console import Console

    rows = summary_table(group_runs(load_runs([runs_root]), smooth=2, final_window=2))
    tables = render_tables(rows)
    assert [t.title for t in tables] == ["fetch", "frozenlake"]
    console = Console(file=io.StringIO(), width=120)
    console.print(tables[1])
    text = console.file.getvalue()
    assert "0.700 ± 0.082" in text and "0.400 ± 0.100" in text
    vlm_line = next(line for line in text.splitlines() if "VLM-PPO" in line)
    assert "300" in vlm_line and "never" in vlm_line and "82%" in vlm_line


# ---------------------------------------------------------------- plot and compare()


def test_figure_has_one_panel_per_env_with_labels_and_consistent_colours(runs_root: Path):
    fig = make_figure(group_runs(load_runs([runs_root])))
    assert [ax.get_title() for ax in fig.axes] == ["fetch", "frozenlake"]
    fetch, frozen = fig.axes
    assert fetch.get_legend_handles_labels()[1] == ["VLM-PPO", "Random"]
    assert frozen.get_legend_handles_labels()[1] == ["VLM-PPO", "VLM zero-shot", "CNN-PPO",
                                                     "Random"]
    colour = {ax.get_title(): dict(zip(ax.get_legend_handles_labels()[1],
                                       (h.get_color() for h in ax.get_legend_handles_labels()[0]),
                                       strict=True)) for ax in fig.axes}
    assert colour["fetch"]["VLM-PPO"] == colour["frozenlake"]["VLM-PPO"]
    assert colour["fetch"]["Random"] == colour["frozenlake"]["Random"]
    assert len(set(colour["frozenlake"].values())) == 4
    assert frozen.get_xlim() == (0.0, 500.0)  # up to the longest curve's grid end (CNN)


def test_compare_writes_png_and_json(runs_root: Path, tmp_path: Path):
    out = tmp_path / "plots" / "fig2.png"
    result = compare([runs_root], out, smooth=2, final_window=2)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert result["png"] == str(out)
    text = json.dumps(result, allow_nan=False)  # strict JSON: no NaN sneaks in
    again = json.loads(text)
    assert set(again["envs"]) == {"fetch", "frozenlake"}
    vlm = again["envs"]["frozenlake"]["VLM-PPO"]
    assert vlm["curve"]["steps"] == [100, 200, 300, 400] and vlm["level"] is None
    assert len(vlm["runs"]) == 3
    np.testing.assert_allclose(vlm["curve"]["mean"], [0.1, 0.2, 1.1 / 3, 1.6 / 3])
    zs = again["envs"]["frozenlake"]["VLM zero-shot"]
    assert zs["curve"] is None and zs["level"]["mean"] == pytest.approx(0.4)
    assert again["table"] == [row for env in again["envs"].values()
                              for row in (e["row"] for e in env.values())]
    assert compare([runs_root])["png"] is None


def test_plot_creates_parent_dirs(runs_root: Path, tmp_path: Path):
    out = plot(group_runs(load_runs([runs_root / "fetch-vlm-0"])), tmp_path / "a" / "b.png")
    assert out.is_file() and out.stat().st_size > 1000


# ---------------------------------------------------------------- bad inputs


def test_no_runs_found(tmp_path: Path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(VlmAgentError, match="no runs found under .*empty"):
        load_runs([tmp_path / "empty"])
    with pytest.raises(VlmAgentError, match="no run directories given"):
        load_runs([])
    with pytest.raises(VlmAgentError, match="no such file or directory"):
        load_runs([tmp_path / "missing"])


def test_train_run_without_metrics(tmp_path: Path):
    run = write_train(tmp_path, "r", "fetch", "vlm", 0, [(1, 0.0, 0.0)])
    (run / "metrics.jsonl").unlink()
    with pytest.raises(VlmAgentError, match=r"train run .*r has no metrics\.jsonl"):
        load_runs([tmp_path])
    (run / "metrics.jsonl").write_text("\n")
    with pytest.raises(VlmAgentError, match=r"metrics\.jsonl is empty"):
        load_runs([run])


def test_run_that_never_finished_an_episode(tmp_path: Path):
    write_train(tmp_path, "r", "fetch", "vlm", 0, [(8, None, None), (16, None, None)])
    with pytest.raises(VlmAgentError, match="logs no finished episode"):
        load_runs([tmp_path])


def test_malformed_json_names_the_file(tmp_path: Path):
    run = write_train(tmp_path, "r", "fetch", "vlm", 0, [(1, 0.0, 0.0)])
    with (run / "metrics.jsonl").open("a") as f:
        f.write('{"global_step": 2, "mean_ret\n')
    with pytest.raises(VlmAgentError, match=r"malformed JSON in .*metrics\.jsonl line 2"):
        load_runs([tmp_path])
    (run / "metrics.jsonl").write_text(json.dumps({"global_step": 1, "mean_return": 0.0}))
    (run / "config.json").write_text("{not json")
    with pytest.raises(VlmAgentError, match=r"malformed JSON in .*r/config\.json"):
        load_runs([run])
    res = write_result(tmp_path, "z", "fetch", "vlm", 0, 0.1, 0.1, 0.1)
    (res / "result.json").write_text('{"env": "fetch",')
    with pytest.raises(VlmAgentError, match=r"malformed JSON in .*z/result\.json"):
        load_runs([res])


def test_bad_options_and_missing_eval_file(runs_root: Path):
    runs = load_runs([runs_root])
    with pytest.raises(VlmAgentError, match="no eval.jsonl"):
        group_runs(runs, source="eval")
    with pytest.raises(VlmAgentError, match="unknown curve source"):
        group_runs(runs, source="tensorboard")
    with pytest.raises(VlmAgentError, match="smoothing window"):
        group_runs(runs, smooth=0)
    with pytest.raises(VlmAgentError, match="final window"):
        group_runs(runs, final_window=0)


def test_errors_are_one_line(tmp_path: Path):
    (tmp_path / "r").mkdir()
    (tmp_path / "r" / "result.json").write_text("[1,\n2,")
    with pytest.raises(VlmAgentError) as err:
        load_runs([tmp_path])
    assert "\n" not in str(err.value)


def write_episodes(root: Path, name: str, env: str, agent: str, seed: int, seeds: list[int],
                   returns: list[float], kind: str = "zeroshot") -> Path:
    run = root / name
    run.mkdir(parents=True)
    result = {"env": env, "agent": agent, "model": None if agent == "random" else "m",
              "episodes": len(returns), "mean_return": float(np.mean(returns)),
              "std_return": float(np.std(returns)), "success_rate": 0.5, "mean_length": 3.0,
              "returns": returns, "seeds": seeds, "seed": seed, "kind": kind}
    if kind == "eval":
        result["checkpoint"] = str(run / "final")
    (run / "result.json").write_text(json.dumps(result))
    return run


def test_findings_are_paired_on_common_episodes_against_hand_computed_values(tmp_path: Path):
    from vlmagent.compare import findings, findings_markdown

    # seed 1 plays env seeds 10, 11; seed 2 plays 20, 21. The random agent also played
    # env seed 99, which nobody else did: it is left out of the pairing.
    write_episodes(tmp_path, "zs1", "fetch", "vlm", 1, [10, 11], [1.0, 0.0])
    write_episodes(tmp_path, "zs2", "fetch", "vlm", 2, [20, 21], [0.5, 0.5])
    write_episodes(tmp_path, "rnd1", "fetch", "random", 1, [10, 11, 99], [0.0, 0.0, 1.0])
    write_episodes(tmp_path, "rnd2", "fetch", "random", 2, [20, 21], [0.5, 0.0])
    write_episodes(tmp_path, "ppo1", "fetch", "vlm", 1, [10, 11], [1.0, 1.0], kind="eval")
    write_episodes(tmp_path, "ppo2", "fetch", "vlm", 2, [20, 21], [1.0, 0.5], kind="eval")
    rows = findings(group_runs(load_runs([tmp_path])))
    by_claim = {r["claim"].split(":")[0]: r for r in rows}
    assert set(by_claim) == {"Q2", "Q3"}  # no CNN-PPO: no Q1
    q2 = by_claim["Q2"]  # zero-shot - random: 1, 0, 0, 0.5
    assert (q2["a"], q2["b"], q2["n"]) == ("VLM zero-shot", "Random", 4)
    assert q2["mean_diff"] == pytest.approx(0.375)
    stderr = np.std([1, 0, 0, 0.5], ddof=1) / 2
    assert q2["stderr"] == pytest.approx(stderr)
    assert q2["t"] == pytest.approx(0.375 / stderr)
    assert q2["ci95"] == pytest.approx([0.375 - 1.96 * stderr, 0.375 + 1.96 * stderr])
    q3 = by_claim["Q3"]  # PPO eval - zero-shot: 0, 1, 0.5, 0
    assert (q3["a"], q3["b"]) == ("VLM-PPO (eval)", "VLM zero-shot")
    assert q3["mean_diff"] == pytest.approx(0.375) and q3["mean_a"] == pytest.approx(0.875)
    # Each seed alone: Q2 seed 1 pairs 10, 11 (1 - 0, 0 - 0), seed 2 pairs 20, 21 (0, 0.5).
    each = {s["seed"]: s for s in q2["each_seed"]}
    assert sorted(each) == [1, 2] and (each[1]["n"], each[2]["n"]) == (2, 2)
    assert each[1]["mean_diff"] == pytest.approx(0.5)
    assert each[2]["mean_diff"] == pytest.approx(0.25)
    assert each[2]["t"] == pytest.approx(0.25 / (np.std([0.0, 0.5], ddof=1) / np.sqrt(2)))
    assert [s["mean_diff"] for s in q3["each_seed"]] == pytest.approx([0.5, 0.25])
    md = findings_markdown(rows)
    assert "| 1: +0.500 (1.0), 2: +0.250 (1.0) |" in md
    assert md.count("\n") == 4 and "| fetch | Q3: VLM-PPO above zero-shot |" in md


def test_compare_writes_findings_next_to_the_figure(tmp_path: Path):
    runs = tmp_path / "runs"
    write_episodes(runs, "zs", "fetch", "vlm", 1, [10, 11], [1.0, 0.0])
    write_episodes(runs, "rnd", "fetch", "random", 1, [10, 11], [0.0, 0.0])
    out = compare([runs], tmp_path / "fig" / "fig2.png")
    assert len(out["findings"]) == 1 and out["findings"][0]["mean_diff"] == pytest.approx(0.5)
    saved = json.loads((tmp_path / "fig" / "findings.json").read_text())
    assert saved == out["findings"]
    assert "Q2: zero-shot above random" in (tmp_path / "fig" / "findings.md").read_text()
    json.dumps(out, allow_nan=False)  # JSON-safe


def test_train_runs_of_different_models_are_kept_apart_as_the_trainer_writes_them(tmp_path: Path):
    """The trainer stores the base model under config["agent"]["model"]."""
    for name, model in (("a", "/models/small"), ("b", "/models/large")):
        run = tmp_path / name
        run.mkdir()
        (run / "config.json").write_text(json.dumps(
            {"env": "fetch", "agent": {"kind": "vlm", "model": model}, "seed": 1}))
        (run / "metrics.jsonl").write_text(json.dumps(
            {"global_step": 256, "mean_return": 0.5, "success_rate": 0.5}) + "\n")
    labels = {g.label for g in group_runs(load_runs([tmp_path]))}
    assert labels == {"VLM-PPO [small]", "VLM-PPO [large]"}
