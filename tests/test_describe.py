"""The description contract: golden texts, every direction case, and a property test."""

from __future__ import annotations

import re

import numpy as np
import pytest

from vlmagent.envs import make_env
from vlmagent.envs.describe import (
    compass_direction,
    describe_frozenlake,
    describe_minigrid_env,
    egocentric_direction,
    egocentric_offset,
)

# ---------------------------------------------------------------- golden texts

ISSUE_EXAMPLE = """I took action noop.
I see:
- a wall 1 step to my north
- a wall 1 step to my west
- a trap 1 step to my east
- the goal 14 steps to my south-east"""


def test_frozenlake_matches_the_contract_example() -> None:
    desc = ["SHFFFFFF", *["FFFFFFFF"] * 6, "FFFFFFFG"]
    assert describe_frozenlake(desc, 0, 0) == ISSUE_EXAMPLE


GOLDEN = {
    ("frozenlake", 0): (
        "I took action noop.\nI see:\n- a wall 1 step to my north\n- a wall 1 step to my west\n"
        "- the goal 14 steps to my south-east"
    ),
    ("fetch", 0): (
        "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
        "My mission is: go get a yellow ball.\nI see:\n- a yellow ball 1 step ahead of me\n"
        "- a purple ball 3 steps ahead of me to the right\n- a blue key 6 steps ahead of me to the left\n"
        "I am carrying nothing."
    ),
    ("fetch", 1): (
        "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
        "My mission is: you must fetch a grey ball.\nI see:\n- a grey wall 1 step to my right\n"
        "- a grey wall 1 step behind me\n- a grey key 3 steps ahead of me to the left\n"
        "- a grey ball 4 steps to my left\n- a purple key 9 steps ahead of me to the left\n"
        "I am carrying nothing."
    ),
    ("gotoredballgrey", 5): (
        "Possible game actions are: move forward, pick up, move left, move right, move back.\n"
        "My mission is: go to the red ball.\nI see:\n- a grey wall 1 step to my right\n"
        "- a grey key 3 steps behind me to the left\n- a red ball 4 steps ahead of me to the left\n"
        "- a grey ball 4 steps behind me to the left\n- a grey key 5 steps ahead of me to the left\n"
        "- a grey ball 5 steps behind me to the left\n- a grey box 6 steps behind me to the left\n"
        "- a grey ball 7 steps behind me to the left\n- a grey key 8 steps behind me to the left\n"
        "I am carrying nothing."
    ),
}


@pytest.mark.parametrize("key", list(GOLDEN), ids=[f"{k[0]}-seed{k[1]}" for k in GOLDEN])
def test_golden_reset_descriptions(key) -> None:
    name, seed = key
    obs, _ = make_env(name, image_size=32).reset(seed=seed)
    assert obs["text"] == GOLDEN[key]


def test_frozenlake_golden_after_steps_with_wider_fov() -> None:
    env = make_env("frozenlake", image_size=32, fov=2)
    env.reset(seed=7)
    env.step(1)  # south
    obs, *_ = env.step(2)  # east
    # Map of seed 7, rows 0-3: SFHFFFHF / FFFFFHFF / FHHFFFHF / FHFFFFFH; the agent is at (1, 1).
    # Ties at distance 2 keep reading order: (-1,1) (0,2) (1,-1) (2,2) (3,1).
    assert obs["text"] == (
        "I took action move east.\nI see:\n"
        "- a trap 1 step to my south\n"
        "- a wall 2 steps to my north\n"
        "- a trap 2 steps to my north-east\n"
        "- a wall 2 steps to my west\n"
        "- a trap 2 steps to my south-east\n"
        "- a trap 2 steps to my south\n"
        "- the goal 12 steps to my south-east"
    )


def test_carrying_and_mission_lines() -> None:
    env = make_env("fetch", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    from minigrid.core.world_object import Key

    base.carrying = Key("red")
    text = describe_minigrid_env(base, env.get_wrapper_attr("action_names"))
    assert text.splitlines()[-1] == "I am carrying a red key."
    assert text.splitlines()[1] == "My mission is: go get a yellow ball."


def test_door_states_and_goal_and_lava_names() -> None:
    from minigrid.core.grid import Grid
    from minigrid.core.world_object import Door, Goal, Lava, Wall

    grid = Grid(5, 5)
    grid.set(0, 2, Wall())
    grid.set(2, 1, Door("blue", is_open=True))
    grid.set(3, 2, Door("red", is_locked=True))
    grid.set(1, 3, Door("yellow"))
    grid.set(4, 4, Goal())
    grid.set(1, 1, Lava())
    grid.set(2, 2, Door("purple", is_open=True))  # under the agent

    class State:
        pass

    s = State()
    s.grid, s.agent_pos, s.agent_dir, s.carrying, s.mission = (
        grid,
        (2, 2),
        3,
        None,
        "get to the goal",
    )
    text = describe_minigrid_env(s, ["move forward"])
    assert text.splitlines()[2:-1] == [
        "I see:",
        "- an open purple door right under me",
        "- an open blue door 1 step ahead of me",
        "- a locked red door 1 step to my right",
        "- lava 2 steps ahead of me to the left",
        "- a yellow door 2 steps behind me to the left",
        "- the green goal square 4 steps behind me to the right",
    ]
    # The wall at (0, 2) is two steps away: walls are listed only when adjacent.
    assert "wall" not in text


# ---------------------------------------------------------------- every direction case


@pytest.mark.parametrize(
    "ahead,right,expected",
    [
        (3, 0, "ahead of me"),
        (2, 1, "ahead of me to the right"),
        (2, -1, "ahead of me to the left"),
        (0, 2, "to my right"),
        (0, -2, "to my left"),
        (-1, 0, "behind me"),
        (-1, 3, "behind me to the right"),
        (-4, -1, "behind me to the left"),
    ],
)
def test_egocentric_directions(ahead: int, right: int, expected: str) -> None:
    assert egocentric_direction(ahead, right) == expected


@pytest.mark.parametrize(
    "agent_dir,offset,expected",
    [
        (0, (1, 0), (1, 0)),  # facing east, thing to the east: ahead
        (0, (0, 1), (0, 1)),  # facing east, thing to the south: right
        (1, (0, 1), (1, 0)),  # facing south, thing to the south: ahead
        (1, (1, 0), (0, -1)),  # facing south, thing to the east: left
        (2, (0, -1), (0, 1)),  # facing west, thing to the north: right
        (3, (0, 1), (-1, 0)),  # facing north, thing to the south: behind
        (3, (-2, -1), (1, -2)),
    ],
)
def test_egocentric_offsets(agent_dir: int, offset, expected) -> None:
    assert egocentric_offset(*offset, agent_dir) == expected


@pytest.mark.parametrize(
    "d,expected",
    [
        ((-1, 0), "to my north"),
        ((2, 0), "to my south"),
        ((0, 3), "to my east"),
        ((0, -1), "to my west"),
        ((-1, 1), "to my north-east"),
        ((-1, -1), "to my north-west"),
        ((2, 5), "to my south-east"),
        ((1, -4), "to my south-west"),
    ],
)
def test_compass_directions(d, expected: str) -> None:
    assert compass_direction(*d) == expected


def test_step_vs_steps() -> None:
    desc = ["SF", "FG"]
    assert describe_frozenlake(desc, 0, 1).endswith("- the goal 1 step to my south")
    assert describe_frozenlake(desc, 0, 0).endswith("- the goal 2 steps to my south-east")
    assert "\n- the goal right under me\n" in describe_frozenlake(desc, 1, 1)


# ---------------------------------------------------------------- property test

LINE = re.compile(r"^- (?P<thing>.+?) (?:(?P<dist>\d+) steps?|right under me)(?: (?P<dir>.+))?$")


def _check_minigrid_line(base, line: str) -> None:
    from vlmagent.envs.describe import object_name

    m = LINE.match(line)
    assert m, line
    thing, dist = m["thing"], int(m["dist"] or 0)
    ax, ay = (int(v) for v in base.agent_pos)
    hits = []
    for y in range(base.grid.height):
        for x in range(base.grid.width):
            obj = base.grid.get(x, y)
            if obj is None or object_name(obj) != thing:
                continue
            if abs(x - ax) + abs(y - ay) != dist:
                continue
            f, r = egocentric_offset(x - ax, y - ay, base.agent_dir)
            if dist == 0 or egocentric_direction(f, r) == m["dir"]:
                hits.append((x, y))
    assert hits, f"nothing matches {line!r}"


def _check_frozenlake_line(base, line: str) -> None:
    m = LINE.match(line)
    assert m, line
    thing, dist = m["thing"], int(m["dist"] or 0)
    n = base.desc.shape[0]
    row, col = divmod(int(base.s), n)
    hits = []
    for r in range(-3, n + 3):
        for c in range(-3, n + 3):
            inside = 0 <= r < n and 0 <= c < n
            kind = (
                "a wall"
                if not inside
                else {b"H": "a trap", b"G": "the goal"}.get(bytes(base.desc[r, c]), None)
            )
            if kind != thing or abs(r - row) + abs(c - col) != dist:
                continue
            if dist == 0 or compass_direction(r - row, c - col) == m["dir"]:
                hits.append((r, c))
    assert hits, f"nothing matches {line!r}"


@pytest.mark.parametrize(
    "name", ["frozenlake", "fetch", "gotoredballgrey", "MiniGrid-KeyCorridorS3R1-v0"]
)
def test_every_listed_thing_is_where_the_line_says(name: str) -> None:
    env = make_env(name, image_size=32, fov=2)
    base = env.unwrapped
    rng = np.random.default_rng(0)
    checked = 0
    obs, _ = env.reset(seed=0)
    for _ in range(150):
        lines = [ln for ln in obs["text"].splitlines() if ln.startswith("- ")]
        dists = [int(LINE.match(ln)["dist"] or 0) for ln in lines]
        assert dists == sorted(dists), obs["text"]  # nearest first
        for ln in lines:
            (_check_frozenlake_line if name == "frozenlake" else _check_minigrid_line)(base, ln)
            checked += 1
        obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            obs, _ = env.reset()
    assert checked > 150


def test_descriptions_are_pure() -> None:
    env = make_env("gotoredballgrey", image_size=32)
    env.reset(seed=2)
    names = env.get_wrapper_attr("action_names")
    assert describe_minigrid_env(env.unwrapped, names) == describe_minigrid_env(
        env.unwrapped, names
    )
