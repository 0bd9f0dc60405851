"""Rule-based English descriptions of gridworld states: the text half of each observation.

Pure functions of the environment state (no RNG, no I/O), so they can be golden-tested
and reused by scripts that generate pretraining data. The format is a contract:
first person, one thing per line as ``- <thing> <distance> <direction>``, distance
``1 step`` / ``N steps`` (Manhattan), nearest first.

FrozenLake uses compass directions (north is up in the image); MiniGrid/BabyAI use
egocentric ones (ahead/behind, left/right of the agent's heading).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

# ---------------------------------------------------------------------------- shared


def distance_text(d: int) -> str:
    """``1 step`` or ``N steps``."""
    return "1 step" if d == 1 else f"{d} steps"


def thing_line(thing: str, distance: int, direction: str) -> str:
    """One line of the ``I see:`` list; distance 0 reads ``right under me``."""
    if distance == 0:
        return f"- {thing} right under me"
    return f"- {thing} {distance_text(distance)} {direction}"


# ---------------------------------------------------------------------------- FrozenLake


def compass_direction(drow: int, dcol: int) -> str:
    """Direction of an offset (rows grow south, columns east), e.g. ``to my north-east``."""
    ns = "north" if drow < 0 else "south" if drow > 0 else ""
    ew = "west" if dcol < 0 else "east" if dcol > 0 else ""
    return "to my " + "-".join(p for p in (ns, ew) if p)


def describe_frozenlake(
    desc: np.ndarray | Sequence[str] | Sequence[bytes],
    row: int,
    col: int,
    last_action: str = "noop",
    fov: int = 1,
) -> str:
    """Describe the FrozenLake state with the agent at (``row``, ``col``).

    Listed: the goal always; traps (holes) and walls (cells outside the grid) whose
    Manhattan distance is at most ``fov``. Ties in distance keep reading order (row-major),
    which for the four neighbours is north, west, east, south.
    """
    grid = frozenlake_rows(desc)
    nrow, ncol = len(grid), len(grid[0])
    things: list[tuple[int, int, int, str]] = []  # (distance, row, col, thing)
    for r in range(row - fov, row + fov + 1):
        span = fov - abs(r - row)
        for c in range(col - span, col + span + 1):
            inside = 0 <= r < nrow and 0 <= c < ncol
            if not inside:
                things.append((abs(r - row) + abs(c - col), r, c, "a wall"))
            elif grid[r][c] == "H":
                things.append((abs(r - row) + abs(c - col), r, c, "a trap"))
    for r in range(nrow):
        for c in range(ncol):
            if grid[r][c] == "G":
                things.append((abs(r - row) + abs(c - col), r, c, "the goal"))
    things.sort(key=lambda t: (t[0], t[1], t[2]))
    lines = [f"I took action {last_action}.", "I see:"]
    lines += [thing_line(t, d, compass_direction(r - row, c - col)) for d, r, c, t in things]
    return "\n".join(lines)


def frozenlake_rows(desc: Any) -> list[str]:
    """A FrozenLake map (gymnasium's bytes array, or a list of str/bytes rows) as str rows."""
    rows = np.asarray(desc).tolist()
    out = []
    for r in rows:
        if isinstance(r, (bytes, str)):
            r = [r]
        out.append("".join(x.decode() if isinstance(x, bytes) else str(x) for x in r))
    return out


# ---------------------------------------------------------------------------- MiniGrid

# MiniGrid's agent_dir: 0 = +x (east), 1 = +y (south), 2 = -x, 3 = -y.
_DIR_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))


def egocentric_offset(dx: int, dy: int, agent_dir: int) -> tuple[int, int]:
    """(cells ahead, cells to the right) of a grid offset for an agent facing ``agent_dir``."""
    fx, fy = _DIR_VEC[agent_dir]
    rx, ry = -fy, fx  # right of heading (y grows downwards)
    return dx * fx + dy * fy, dx * rx + dy * ry


def egocentric_direction(ahead: int, right: int) -> str:
    """``ahead of me``, ``behind me to the left``, ``to my right``, ..."""
    side = "right" if right > 0 else "left" if right < 0 else ""
    if ahead > 0:
        return "ahead of me" + (f" to the {side}" if side else "")
    if ahead < 0:
        return "behind me" + (f" to the {side}" if side else "")
    return f"to my {side}" if side else "right under me"


def object_name(obj: Any) -> str | None:
    """English name of a MiniGrid world object, or None for walls'n'floor handled elsewhere."""
    t = obj.type
    if t in ("key", "ball", "box"):
        return f"a {obj.color} {t}"
    if t == "door":
        if obj.is_open:
            return f"an open {obj.color} door"
        if obj.is_locked:
            return f"a locked {obj.color} door"
        return f"a {obj.color} door"
    if t == "goal":
        return "the green goal square"
    if t == "lava":
        return "lava"
    if t == "wall":
        return f"a {obj.color} wall"
    return None


def describe_minigrid(
    grid: Any,
    agent_pos: Iterable[int],
    agent_dir: int,
    carrying: Any,
    mission: str,
    action_names: Sequence[str],
) -> str:
    """Describe a MiniGrid/BabyAI state egocentrically.

    Every object in the full grid except walls and floor is listed, at any distance;
    walls only when adjacent (Manhattan distance 1). Ties in distance: ahead before
    behind, right before left.
    """
    ax, ay = (int(v) for v in agent_pos)
    seen: list[tuple[int, int, int, str]] = []  # (distance, -ahead, -right, line)
    for y in range(grid.height):
        for x in range(grid.width):
            obj = grid.get(x, y)
            if obj is None or obj.type == "floor":
                continue
            dist = abs(x - ax) + abs(y - ay)
            if obj.type == "wall" and dist != 1:
                continue
            name = object_name(obj)
            if name is None:
                continue
            ahead, right = egocentric_offset(x - ax, y - ay, agent_dir)
            line = thing_line(name, dist, egocentric_direction(ahead, right))
            seen.append((dist, -ahead, -right, line))
    seen.sort(key=lambda t: t[:3])
    held = object_name(carrying) if carrying is not None else "nothing"
    mission = mission.strip()
    if not mission.endswith((".", "!", "?")):
        mission += "."
    lines = [
        f"Possible game actions are: {', '.join(action_names)}.",
        f"My mission is: {mission}",
        "I see:",
        *(s[3] for s in seen),
        f"I am carrying {held}.",
    ]
    return "\n".join(lines)


def describe_minigrid_env(env: Any, action_names: Sequence[str]) -> str:
    """:func:`describe_minigrid` for an (unwrapped) MiniGridEnv."""
    return describe_minigrid(
        env.grid, env.agent_pos, env.agent_dir, env.carrying, env.mission, action_names
    )
