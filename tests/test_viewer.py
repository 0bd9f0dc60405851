"""The episode viewer: recording in evaluate(), the page's content against the agents' own
outputs, --html on eval/zeroshot/train/compare, bad paths, and the page in headless Chromium."""

from __future__ import annotations

import base64
import io
import json
from html.parser import HTMLParser

import numpy as np
import pytest
import torch
from PIL import Image
from typer.testing import CliRunner

from vlmagent.agents import make_agent
from vlmagent.cli import app
from vlmagent.evaluate import EpisodeRecord, StepRecord, evaluate

runner = CliRunner()


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_torch_thread):
    """Small nets: one torch thread (see conftest)."""


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


# ---------------------------------------------------------------- reading a page back


class Page(HTMLParser):
    """The parts of an episode page the tests check, read back from the HTML alone."""

    CAPTURE = {"description", "state-prompt", "shared", "value", "reward", "terminated",
               "truncated"}

    def __init__(self, text: str) -> None:
        super().__init__()
        self.episodes: list[dict] = []
        self.steps: list[dict] = []  # every article, final observations included
        self.tags: list[tuple[str, dict]] = []
        self._capture: str | None = None
        self._in_continuations = False
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append((tag, a))
        classes = set((a.get("class") or "").split())
        if tag == "section" and "episode" in classes:
            self.episodes.append(a)
        elif tag == "article" and "step" in classes:
            self.steps.append({"attrs": a, "final": "final" in classes, "rows": [],
                               "images": {}, "text": {}, "continuations": []})
        if not self.steps:
            return
        step = self.steps[-1]
        if tag == "tr" and "action" in classes:
            step["rows"].append(a)
        elif tag == "img":
            step["images"][a["class"]] = a
        elif tag == "ol" and "continuations" in classes:
            self._in_continuations = True
        elif tag == "pre" and self._in_continuations:
            step["continuations"].append("")
            self._capture = "continuation"
        elif tag in ("pre", "dd") and classes & self.CAPTURE:
            self._capture = next(iter(classes & self.CAPTURE))
            step["text"][self._capture] = ""

    def handle_endtag(self, tag):
        if tag in ("pre", "dd"):
            self._capture = None
        elif tag == "ol":
            self._in_continuations = False

    def handle_data(self, data):
        if self._capture == "continuation":
            self.steps[-1]["continuations"][-1] += data
        elif self._capture is not None:
            self.steps[-1]["text"][self._capture] += data


def decode_png(uri: str) -> np.ndarray:
    prefix = "data:image/png;base64,"
    assert uri.startswith(prefix)
    with Image.open(io.BytesIO(base64.b64decode(uri[len(prefix):]))) as im:
        return np.asarray(im.convert("RGB"))


def check_self_contained(page: Page, text: str) -> None:
    """Nothing is fetched: no external src/href, no external script or stylesheet."""
    for tag, attrs in page.tags:
        for key in ("src", "href"):
            value = attrs.get(key)
            if value is not None:
                assert value.startswith(("data:", "#")), (tag, value[:60])
        assert tag != "link"
    assert "http://" not in text and "https://" not in text


def check_structure(page: Page, stats) -> None:
    """Every step of every episode present, probabilities a distribution, the chosen action
    marked once, the episode summaries equal to the evaluation's numbers."""
    assert [int(e["data-seed"]) for e in page.episodes] == stats.seeds
    assert [float(e["data-return"]) for e in page.episodes] == pytest.approx(stats.returns)
    assert [int(e["data-length"]) for e in page.episodes] == stats.lengths
    for i, length in enumerate(stats.lengths):
        mine = [s for s in page.steps if int(s["attrs"]["data-episode"]) == i]
        assert [int(s["attrs"]["data-step"]) for s in mine] == list(range(length + 1))
        assert [s["final"] for s in mine] == [False] * length + [True]
        acting = mine[:-1]
        ends = [s["attrs"]["data-terminated"] == "1" or s["attrs"]["data-truncated"] == "1"
                for s in acting]
        assert ends == [False] * (length - 1) + [True]
        total = sum(float(s["attrs"]["data-reward"]) for s in acting)
        assert total == pytest.approx(stats.returns[i])
        for s in acting:
            probs = [float(r["data-prob"]) for r in s["rows"]]
            assert sum(probs) == pytest.approx(1.0, abs=1e-6)
            assert all(0.0 <= p <= 1.0 for p in probs)
            chosen = [int(r["data-index"]) for r in s["rows"] if "chosen" in r["class"]]
            assert chosen == [int(s["attrs"]["data-action"])]


# ---------------------------------------------------------------- recording


def test_recording_keeps_every_step_and_changes_no_result() -> None:
    agent = make_agent("random", env="fetch")
    opts = {"image_size": 32}
    plain = evaluate(agent, "fetch", episodes=5, seed=2, env_options=opts)
    rec = evaluate(agent, "fetch", episodes=5, seed=2, env_options=opts, record=3)
    assert rec.returns == plain.returns and rec.lengths == plain.lengths
    assert plain.records == [] and len(rec.records) == 3  # only the first 3 are kept
    for record, seed, ret, length in zip(rec.records, rec.seeds, rec.returns, rec.lengths,
                                         strict=False):
        assert record.seed == seed and record.length == length
        assert record.ret == pytest.approx(ret)
        assert record.final_image.shape == (32, 32, 3)
        assert all(s.value is None and s.scores is None for s in record.steps)  # random agent
        assert np.allclose([s.probs for s in record.steps], 0.2)


# ---------------------------------------------------------------- the page's content


@pytest.fixture(scope="module")
def zeroshot_pages(tmp_path_factory):
    """`vlmagent zeroshot --html` for the bundled VLM and for the random agent (frozenlake,
    3 episodes, 48 px frames): (folder, {agent: (page path, result row)})."""
    root = tmp_path_factory.mktemp("zeroshot-html")
    out = {}
    for agent in ("vlm", "random"):
        page = root / f"{agent}.html"
        res = invoke("zeroshot", "--env", "frozenlake", "--agent", agent, "--episodes", "3",
                     "--image-size", "48", "--html", page, "--out", root / f"zs-{agent}",
                     "--json")
        assert res.exit_code == 0, res.output
        out[agent] = (page, json.loads(res.output.strip().splitlines()[-1]))
    return root, out


@pytest.mark.slow
def test_vlm_page_matches_the_agent_on_the_recorded_observations(zeroshot_pages) -> None:
    from vlmagent.evaluate import EpisodeStats

    _, pages = zeroshot_pages
    path, row = pages["vlm"]
    assert row["html"] == str(path)
    text = path.read_text()
    page = Page(text)
    check_self_contained(page, text)
    check_structure(page, EpisodeStats.from_dict(row))
    assert "log-likelihood (Eq. 1)" in text
    # The agent again, on what the page shows: the observation decoded from the page's PNG
    # (lossless) and its description; every number on the page must be the agent's.
    agent = make_agent("vlm", env="frozenlake", env_options={"image_size": 48})
    acting = [s for s in page.steps if not s["final"]]
    images = np.stack([decode_png(s["images"]["obs"]["src"]) for s in acting])
    texts = [s["text"]["description"] for s in acting]
    assert images.shape[1:] == (48, 48, 3)
    obs = {"image": images, "text": texts}
    logits, values = agent.policy(obs)
    probs = torch.softmax(logits.float(), -1)
    scores = agent.action_log_likelihoods(obs)
    page_probs = torch.tensor([[float(r["data-prob"]) for r in s["rows"]] for s in acting])
    page_scores = torch.tensor([[float(r["data-score"]) for r in s["rows"]] for s in acting],
                               dtype=torch.float64)
    page_values = torch.tensor([float(s["attrs"]["data-value"]) for s in acting])
    assert torch.allclose(page_probs, probs, atol=1e-5)
    assert torch.allclose(page_scores, scores, atol=1e-4)
    assert torch.allclose(page_values, values.detach().float(), atol=1e-5)
    # The visible numbers are the same values, rounded.
    assert [s["text"]["value"] for s in acting[:5]] == [f"{float(v):.4f}" for v in values[:5].detach()]
    # The prompt as built for the model, and the image as the model received it.
    model_images = agent.model_images({"image": images[:5], "text": texts[:5]})
    for s, t, shown in zip(acting[:5], texts[:5], model_images, strict=True):
        assert s["text"]["state-prompt"] == agent.prompts.state_prompt(t)
        # The model's exact input text: the shared part, then each action's end.
        assert [s["text"]["shared"] + c for c in s["continuations"]] == agent.action_prompts(t)
        assert np.array_equal(decode_png(s["images"]["model-input"]["src"]), shown)
        assert shown.shape == (32, 32, 3)  # the bundled model's vision tower reads 32 px


def test_random_page_has_no_value_and_no_prompt(zeroshot_pages) -> None:
    from vlmagent.evaluate import EpisodeStats

    _, pages = zeroshot_pages
    path, row = pages["random"]
    text = path.read_text()
    page = Page(text)
    check_structure(page, EpisodeStats.from_dict(row))
    acting = [s for s in page.steps if not s["final"]]
    assert all("data-value" not in s["attrs"] for s in acting)
    assert all(s["text"]["value"] == "n/a (no value estimate)" for s in acting)
    assert all("data-score" not in r for s in acting for r in s["rows"])
    assert all("state-prompt" not in s["text"] and "model-input" not in s["images"]
               for s in acting)
    assert "This agent reads no text" in text


def test_cnn_page_values_and_input_frames_are_the_networks(tmp_path) -> None:
    from vlmagent.viewer import episode_report_html

    torch.manual_seed(0)
    agent = make_agent("cnn", env="gotoredballgrey", image_size=40)
    stats = evaluate(agent, "gotoredballgrey", episodes=2, seed=0,
                     env_options={"image_size": 56}, record=2)
    text = episode_report_html(stats.records, agent.action_names, title="cnn",
                               score_name=agent.score_name)
    page = Page(text)
    check_structure(page, stats)
    acting = [s for s in page.steps if not s["final"]]
    images = np.stack([decode_png(s["images"]["obs"]["src"]) for s in acting])
    texts = [s["text"]["description"] for s in acting]
    logits, values = agent.policy({"image": images, "text": texts})
    page_values = torch.tensor([float(s["attrs"]["data-value"]) for s in acting])
    assert torch.allclose(page_values, values.detach(), atol=1e-5)
    page_probs = torch.tensor([[float(r["data-prob"]) for r in s["rows"]] for s in acting])
    assert torch.allclose(page_probs, torch.softmax(logits, -1).detach(), atol=1e-6)
    # The frame the network reads: area-resized to 40 px.
    x = torch.as_tensor(images[:1]).permute(0, 3, 1, 2).float() / 255
    small = torch.nn.functional.interpolate(x, size=(40, 40), mode="area")
    expected = (small * 255).round().to(torch.uint8).permute(0, 2, 3, 1)[0].numpy()
    assert np.array_equal(decode_png(acting[0]["images"]["model-input"]["src"]), expected)
    assert "log-likelihood" not in text and "This agent reads no text" in text


def test_every_text_is_escaped() -> None:
    from vlmagent.viewer import episode_report_html

    evil = '<script>alert("x")</script> & <b>'
    image = np.zeros((8, 8, 3), np.uint8)
    image[2:5, 2:5] = 200
    step = StepRecord(image=image, text=evil, probs=np.array([0.25, 0.75]), action=1,
                      reward=1.0, terminated=True, truncated=False, value=0.5,
                      scores=np.array([-2.0, -0.9]), state_prompt=f"state {evil}",
                      model_prompts=[f"{evil} a", f"{evil} <i>"])
    record = EpisodeRecord(seed=7, steps=[step], final_image=image, final_text=evil)
    text = episode_report_html([record], ["go <left>", "go & right"], title=evil,
                               meta={"model": evil}, score_name="score <1>")
    assert "<script>alert" not in text and "<b>" not in text and "<i>" not in text
    assert "&lt;script&gt;alert(&quot;x&quot;)&lt;/script&gt; &amp; &lt;b&gt;" in text
    assert "go &lt;left&gt;" in text and "go &amp; right" in text and "score &lt;1&gt;" in text
    page = Page(text)
    assert page.steps[0]["text"]["description"] == evil  # read back exactly
    assert page.steps[0]["text"]["state-prompt"] == f"state {evil}"
    assert text.count("<script>") == 1  # the page's own navigation script only


def test_three_episodes_of_224_pixel_frames_stay_small(tmp_path) -> None:
    from vlmagent.viewer import write_episode_report

    agent = make_agent("random", env="fetch")
    stats = evaluate(agent, "fetch", episodes=3, seed=0, record=3)
    size = write_episode_report(tmp_path / "r.html", stats.records, agent, title="size")
    steps = sum(stats.lengths)
    assert stats.records[0].steps[0].image.shape == (224, 224, 3)
    assert size / steps < 4000, (size, steps)  # bytes per step, the frame included


# ---------------------------------------------------------------- the commands


def test_train_and_eval_html_for_a_cnn(tmp_path) -> None:
    run = tmp_path / "run"
    page = tmp_path / "train.html"
    res = invoke("train", "--env", "frozenlake", "--agent", "cnn", "--cnn-image-size", "40",
                 "--image-size", "48", "--num-envs", "2", "--num-steps", "16", "--total-steps",
                 "32", "--final-eval-episodes", "2", "--html", page, "--out", run, "--json")
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output.strip().splitlines()[-1])
    assert summary["html"] == str(page)
    held = json.loads((run / "heldout.json").read_text())
    parsed = Page(page.read_text())
    assert [int(e["data-seed"]) for e in parsed.episodes] == held["final"]["seeds"]
    assert [float(e["data-return"]) for e in parsed.episodes] == held["final"]["returns"]

    ev = tmp_path / "eval.html"
    res = invoke("eval", "--checkpoint", run, "--episodes", "3", "--html", ev,
                 "--out", tmp_path / "ev", "--json")
    assert res.exit_code == 0, res.output
    row = json.loads(res.output.strip().splitlines()[-1])
    assert row["html"] == str(ev)
    from vlmagent.evaluate import EpisodeStats

    text = ev.read_text()
    parsed = Page(text)
    check_structure(parsed, EpisodeStats.from_dict(row))
    assert "checkpoint at step 32" in text and all("data-value" in s["attrs"]
                                                   for s in parsed.steps if not s["final"])


@pytest.mark.parametrize("command", ["zeroshot", "eval", "train", "compare"])
@pytest.mark.parametrize("where,needle", [
    ("missing/report.html", "does not exist"),
    (".", "is a directory"),
    ("report.txt", "needs an .html file name"),
])
def test_bad_html_paths_are_one_line_errors(command, where, needle, tmp_path) -> None:
    target = tmp_path / where
    args = {"zeroshot": ["--agent", "random"], "eval": ["--checkpoint", tmp_path],
            "train": ["--agent", "cnn"], "compare": [tmp_path]}[command]
    res = invoke(command, *args, "--html", target)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0]
    assert not (tmp_path / "runs").exists()  # nothing ran


def test_train_html_needs_a_final_evaluation(tmp_path) -> None:
    res = invoke("train", "--agent", "cnn", "--final-eval-episodes", "0", "--html",
                 tmp_path / "t.html", "--out", tmp_path / "run")
    assert res.exit_code == 2 and "--final-eval-episodes" in res.output
    assert not (tmp_path / "run").exists()


def test_resume_html_needs_the_runs_final_evaluation_before_training(tmp_path) -> None:
    run = tmp_path / "run"
    res = invoke("train", "--env", "frozenlake", "--agent", "cnn", "--cnn-image-size", "40",
                 "--num-envs", "2", "--num-steps", "16", "--total-steps", "32",
                 "--final-eval-episodes", "0", "--out", run, "--json")
    assert res.exit_code == 0, res.output
    before = (run / "metrics.jsonl").read_text()
    res = invoke("train", "--resume", run, "--total-steps", "64", "--html", tmp_path / "t.html")
    assert res.exit_code == 2 and "--final-eval-episodes" in res.output, res.output
    assert (run / "metrics.jsonl").read_text() == before  # refused before training


def test_compare_html_holds_the_figure_tables_and_findings(zeroshot_pages, tmp_path) -> None:
    from vlmagent.compare import (
        FINDINGS_COLUMNS,
        SUMMARY_COLUMNS,
        findings_cells,
        findings_markdown,
        summary_cells,
    )

    root, _ = zeroshot_pages
    png, page = tmp_path / "fig.png", tmp_path / "report.html"
    res = invoke("compare", root / "zs-vlm", root / "zs-random", "--out", png, "--html", page,
                 "--json")
    assert res.exit_code == 0, res.output
    result = json.loads(res.output)
    assert result["html"] == str(page)
    text = page.read_text()
    parsed = Page(text)
    check_self_contained(parsed, text)
    figure = [a for t, a in parsed.tags if t == "img" and a.get("class") == "figure"]
    assert len(figure) == 1
    assert base64.b64decode(figure[0]["src"].split(",", 1)[1]) == png.read_bytes()
    import html as html_lib

    for row in result["table"]:
        cells = "".join(f"<td>{html_lib.escape(c)}</td>" for c in summary_cells(row))
        assert cells in text
    assert len(result["findings"]) == 1  # Q2: zero-shot vs random, paired on 3 episodes
    finding = result["findings"][0]
    cells = findings_cells(finding)
    assert "".join(f"<td>{html_lib.escape(c)}</td>" for c in cells) in text
    md = (png.parent / "findings.md").read_text()
    assert md == findings_markdown(result["findings"])  # one formatting for both
    assert "| " + " | ".join(cells) + " |" in md
    for col in (*SUMMARY_COLUMNS, *FINDINGS_COLUMNS):
        assert f"<th>{html_lib.escape(col)}</th>" in text


def test_grid_records_first_seed_episodes_and_compare_html_links_them(tmp_path) -> None:
    """`compare --env ... --record 2`: each env and agent's seed-1 evaluation keeps its first
    2 episodes as the viewer's page beside its result (the same episodes: seeds, returns,
    lengths); seed 2 has none; `compare --html` copies the pages beside the report and
    links them."""
    from vlmagent.evaluate import EpisodeStats
    from vlmagent.rundir import EPISODES_PAGE

    grid = tmp_path / "grid"
    res = invoke("compare", "--env", "frozenlake", "--agents", "zeroshot,random", "--seeds", "2",
                 "--episodes", "3", "--record", "2", "--image-size", "48", "--out", grid,
                 "--json")
    assert res.exit_code == 0, res.output
    for agent in ("zeroshot", "random"):
        cell = grid / "frozenlake" / f"{agent}-seed1"
        row = json.loads((cell / "result.json").read_text())
        text = (cell / EPISODES_PAGE).read_text()
        page = Page(text)
        check_self_contained(page, text)
        first = EpisodeStats.from_dict(row)
        first.seeds, first.returns, first.lengths = (first.seeds[:2], first.returns[:2],
                                                     first.lengths[:2])
        check_structure(page, first)
        assert not (grid / "frozenlake" / f"{agent}-seed2" / EPISODES_PAGE).exists()
    report = tmp_path / "docs" / "fig.html"
    report.parent.mkdir()
    res = invoke("compare", grid, "--out", tmp_path / "docs" / "fig.png", "--html", report)
    assert res.exit_code == 0, res.output
    text = report.read_text()
    links = sorted(a["href"] for t, a in Page(text).tags if t == "a" and "href" in a)
    assert links == ["fig-episodes/frozenlake-random-seed1.html",
                     "fig-episodes/frozenlake-zeroshot-seed1.html"]
    for href in links:
        name = href.split("/")[1].removeprefix("frozenlake-").removesuffix(".html")
        copied = (report.parent / href).read_text()
        assert copied == (grid / "frozenlake" / name / EPISODES_PAGE).read_text()
    res = invoke("compare", "--env", "frozenlake", "--record", "-1", "--out", grid)
    assert res.exit_code == 2 and "--record must not be negative" in res.output


# ---------------------------------------------------------------- in a real browser


@pytest.mark.slow
def test_the_page_in_headless_chromium(zeroshot_pages, tmp_path) -> None:
    from vlmagent.chromium import find_chromium
    from vlmagent.viewer import browse, image_is_blank, write_episode_report

    if find_chromium() is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium; .ci/run "
                    "installs it when it can)")
    # Three episodes of 224 px frames from the bundled VLM, as the README's screenshot.
    agent = make_agent("vlm", env="fetch")
    stats = evaluate(agent, "fetch", episodes=3, seed=0, record=3)
    path = tmp_path / "report.html"
    write_episode_report(path, stats.records, agent, title="browser test")
    first, after_right, after_next, after_left = browse(
        path, keys=["ArrowRight", "n", "ArrowLeft"])
    assert first.visible == ["e0-s0"] and first.position.startswith("episode 1 of 3")
    assert after_right.visible == ["e0-s1"] and "step 2 of" in after_right.position
    assert after_next.visible == ["e1-s0"] and after_next.position.startswith("episode 2 of 3")
    # Left from an episode's first step goes back to the previous episode's final frame.
    assert after_left.visible == ["e0-end"]
    for view in (first, after_right, after_next):
        assert view.scroll_y == 0  # the page stays at its top: the controls in view
        assert view.image_loaded and view.image_box[2] >= 224 and view.image_box[3] >= 224
        assert not image_is_blank(view.screenshot, view.image_box)  # the frame is drawn
    assert first.screenshot != after_right.screenshot


def test_a_browser_that_does_not_start_is_an_error_not_a_hang(tmp_path) -> None:
    from vlmagent.chromium import Chromium, DevToolsError

    fake = tmp_path / "chromium"
    fake.write_text("#!/bin/sh\nexit 1\n")
    fake.chmod(0o755)
    with pytest.raises(DevToolsError), Chromium(binary=str(fake), timeout=10):
        pass

