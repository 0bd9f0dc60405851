"""The grid's named agents (vlmagent.agents.lineup.GRID_AGENTS): one record says each one's
kind, policy option, training, run-folder name and label, and every user of the names
(the grid's cells, default run folders, compare's labels, the CLI) reads them from it."""

from pathlib import Path

import pytest

from vlmagent.agents import AGENTS, kind_options
from vlmagent.agents.lineup import DEFAULT_GRID_AGENTS, GRID_AGENTS, grid_agent, kinds
from vlmagent.compare.labels import result_label, train_label
from vlmagent.errors import VlmAgentError
from vlmagent.grid import Cell
from vlmagent.runs import run_name


def description(record):
    return {"kind": record.kind, **({"config": record.options} if record.policy else {})}


@pytest.mark.parametrize("record", GRID_AGENTS.values(), ids=list(GRID_AGENTS))
def test_each_record_is_what_its_runs_are_made_and_called_by(record):
    assert record.kind in AGENTS
    assert not record.trains or AGENTS[record.kind].trains
    cell = Cell("fetch", record.name, 1, Path("x"))
    assert (cell.kind, cell.policy, cell.trains) == (record.kind, record.options, record.trains)
    assert run_name(record.kind, record.policy) == record.run_name
    if record.trains:
        assert train_label(description(record)) == record.label
        assert result_label({"agent": record.kind, "policy": record.policy, "kind": "eval"}) \
            == f"{record.label} (eval)"
    else:
        assert result_label({"agent": record.kind, "policy": record.policy,
                             "kind": "zeroshot"}) == record.label


def test_the_names_and_labels_of_the_paper_and_the_generating_policy():
    assert DEFAULT_GRID_AGENTS == ("vlm", "zeroshot", "cnn", "random")
    assert [(a.name, a.run_name, a.label) for a in GRID_AGENTS.values()] == [
        ("vlm", "vlm", "VLM-PPO"), ("zeroshot", "vlm", "VLM zero-shot"),
        ("cnn", "cnn", "CNN-PPO"), ("random", "random", "Random"),
        ("vlm-gen", "vlm-gen", "VLM-gen-PPO"), ("zeroshot-gen", "vlm-gen", "VLM-gen zero-shot"),
    ]
    assert kinds(trains=True) == ("vlm", "cnn") and kinds(trains=False) == ("vlm", "random")
    # The scoring policy named explicitly is the kind's default record.
    assert grid_agent("vlm", "score", trains=True) is GRID_AGENTS["vlm"]
    assert grid_agent("alien") is None and run_name("alien", None) == "alien"


def test_labels_of_runs_no_record_describes():
    assert train_label("random") == "RANDOM-PPO"  # a random agent through the trainer
    assert result_label({"agent": "random", "kind": "eval"}) == "Random"
    assert result_label({"agent": "cnn", "kind": "zeroshot"}) == "CNN zero-shot"
    assert result_label({"agent": "alien", "checkpoint": "c"}) == "ALIEN-PPO (eval)"
    assert train_label({}) == "unknown-PPO" and result_label({}) == "UNKNOWN zero-shot"


def test_each_kind_takes_its_own_settings_group():
    from vlmagent import cli

    groups = {g.name for g in (cli.VLM_OPTIONS, cli.CNN_OPTIONS)}
    assert {a.settings for a in AGENTS.values()} - {None} <= groups
    given = {"vlm": {"lora_r": 4}, "cnn": {"image_size": 40}}
    assert kind_options("vlm", given) == {"lora_r": 4}
    assert kind_options("cnn", given) == {"image_size": 40}
    assert kind_options("random", given) == {}
    assert kind_options("cnn", {"vlm": {"lora_r": 4}}) == {}
    with pytest.raises(VlmAgentError, match="unknown agent 'alien'"):
        kind_options("alien", given)
