"""Optimal-action oracles: FrozenLake, and MiniGrid/BabyAI under the paper's macro actions
or MiniGrid's native ones.

They label the pretraining corpus, so "optimal" means optimal for the action set the
agent really has, not for the env's native one:

- FrozenLake: shortest path to the goal over non-hole cells, 4 moves, bumping the edge
  of the map leaves the agent in place (so it is never optimal). Moves are returned in
  FrozenLake's own order (west, south, east, north).
- MiniGrid: breadth-first search over (x, y, direction) states where one edge is one
  MACRO (``move left`` = turn left + forward, ``move back`` = turn left twice + forward),
  each macro simulated sub-step by sub-step on the grid, because that is where a macro
  departs from a plain move: a blocked forward still leaves the turn done, and BabyAI
  checks its GoTo goal after every native step, so a macro's turn alone can succeed.
  Forward enters only free or overlappable cells; lava and (for other tasks than
  ``reach``) the goal square end the episode, so a macro that enters them is never chosen.
  With ``plans=NATIVE_PLANS`` every edge is one native action instead (``--actions
  native``: drop, toggle and done change nothing here and are never optimal).

Tasks (``task`` argument):

- ``goto``: BabyAI GoTo semantics: success as soon as the agent faces a target after any
  sub-step (including ``pick up`` when already facing it, which leaves the agent facing it).
- ``pickup``: reach a state that faces a target after a whole macro, then ``pick up``;
  ``pick up`` facing anything else is a failure (MiniGrid Fetch ends the episode, BabyAI
  leaves the agent holding the wrong object).
- ``reach``: step onto a target cell (MiniGrid's green goal square).

The objects never move here (nobody drops or pushes anything), so the grid is static.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

import numpy as np

from vlmagent.envs.describe import frozenlake_rows
from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS, FROZENLAKE_MOVES
from vlmagent.envs.wrappers import MACRO_ACTIONS, NATIVE_MINIGRID_ACTIONS

# ---------------------------------------------------------------------------- FrozenLake

assert len(FROZENLAKE_MOVES) == len(FROZENLAKE_ACTIONS)


def frozenlake_distances(desc: Any) -> np.ndarray:
    """Steps from every cell to the goal without touching a hole; -1 where unreachable.

    Holes and the goal's own cell: -1 and 0. Moves are reversible (bumps are self-loops),
    so one BFS from the goal over the 4-neighbour graph of non-hole cells suffices.
    """
    rows = frozenlake_rows(desc)
    nrow, ncol = len(rows), len(rows[0])
    dist = np.full((nrow, ncol), -1, dtype=np.int64)
    queue: deque[tuple[int, int]] = deque()
    for r in range(nrow):
        for c in range(ncol):
            if rows[r][c] == "G":
                dist[r, c] = 0
                queue.append((r, c))
    while queue:
        r, c = queue.popleft()
        for dr, dc in FROZENLAKE_MOVES:
            nr, nc = r + dr, c + dc
            if 0 <= nr < nrow and 0 <= nc < ncol and dist[nr, nc] < 0 and rows[nr][nc] != "H":
                dist[nr, nc] = dist[r, c] + 1
                queue.append((nr, nc))
    return dist


def frozenlake_best_actions(
    desc: Any, row: int, col: int, distances: np.ndarray | None = None
) -> list[int]:
    """Every first move of a shortest hole-free path to the goal, in action order.

    Empty when the agent is on the goal or a hole, or the goal is unreachable.
    ``distances`` (from :func:`frozenlake_distances`) saves recomputing them per cell.
    """
    rows = frozenlake_rows(desc)
    dist = frozenlake_distances(rows) if distances is None else distances
    nrow, ncol = len(rows), len(rows[0])
    here = int(dist[row, col])
    if rows[row][col] in "GH" or here <= 0:
        return []
    best = []
    for a, (dr, dc) in enumerate(FROZENLAKE_MOVES):
        nr, nc = row + dr, col + dc
        if 0 <= nr < nrow and 0 <= nc < ncol and rows[nr][nc] != "H" and dist[nr, nc] == here - 1:
            best.append(a)
    return best


def frozenlake_trap_moves(desc: Any, row: int, col: int) -> list[int]:
    """The moves that step into a hole from (``row``, ``col``), in action order."""
    rows = frozenlake_rows(desc)
    nrow, ncol = len(rows), len(rows[0])
    out = []
    for a, (dr, dc) in enumerate(FROZENLAKE_MOVES):
        nr, nc = row + dr, col + dc
        if 0 <= nr < nrow and 0 <= nc < ncol and rows[nr][nc] == "H":
            out.append(a)
    return out


# ---------------------------------------------------------------------------- MiniGrid

#: The macro names, in the wrapper's action order.
MACRO_NAMES: tuple[str, ...] = tuple(MACRO_ACTIONS)
#: Native sub-steps of each macro (0 left, 1 right, 2 forward, 3 pick up).
MACRO_PLANS: tuple[tuple[int, ...], ...] = tuple(MACRO_ACTIONS.values())
#: MiniGrid's native actions as one-step plans, in their order (drop, toggle and done
#: change nothing the oracle models: empty plans).
NATIVE_PLANS: tuple[tuple[int, ...], ...] = ((0,), (1,), (2,), (3,), (), (), ())
PICKUP = MACRO_NAMES.index("pick up")
#: The macros that move or turn the agent (everything but ``pick up``).
MOVE_MACROS: tuple[int, ...] = tuple(i for i in range(len(MACRO_NAMES)) if i != PICKUP)

#: Cell kinds of :func:`cell_kinds`.
FREE, BLOCKED, LAVA, GOAL = 0, 1, 2, 3
TASKS = ("goto", "pickup", "reach")

# MiniGrid's agent_dir: 0 = +x (east), 1 = +y (south), 2 = -x, 3 = -y.
_DIR_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))

State = tuple[int, int, int]  # (x, y, dir)


def cell_kinds(grid: Any) -> np.ndarray:
    """(height, width) array of FREE / BLOCKED / LAVA / GOAL for a MiniGrid ``Grid``.

    FREE: empty or overlappable (floor, open door); BLOCKED: walls, objects, closed
    or locked doors.
    """
    kinds = np.full((grid.height, grid.width), FREE, dtype=np.int8)
    for y in range(grid.height):
        for x in range(grid.width):
            obj = grid.get(x, y)
            if obj is None:
                continue
            if obj.type == "lava":
                kinds[y, x] = LAVA
            elif obj.type == "goal":
                kinds[y, x] = GOAL
            elif not obj.can_overlap():
                kinds[y, x] = BLOCKED
    return kinds


def front_pos(x: int, y: int, d: int) -> tuple[int, int]:
    """The cell the agent at (x, y) facing ``d`` looks at."""
    dx, dy = _DIR_VEC[d]
    return x + dx, y + dy


def simulate_macro(
    kinds: np.ndarray,
    state: State,
    macro: int,
    targets: frozenset[tuple[int, int]] = frozenset(),
    task: str | None = None,
) -> tuple[str, State]:
    """Run macro ``macro`` from ``state``: (``"success"`` | ``"fatal"`` | ``"moved"``, new state).

    ``task=None`` simulates movement only (no success test); ``pick up`` is then a no-op.
    ``"moved"`` also covers a macro that changed nothing (a bump).
    """
    return simulate_plan(kinds, state, MACRO_PLANS[macro], targets, task)


def simulate_plan(
    kinds: np.ndarray,
    state: State,
    plan: tuple[int, ...],
    targets: frozenset[tuple[int, int]] = frozenset(),
    task: str | None = None,
) -> tuple[str, State]:
    """Run the native sub-steps ``plan`` (0 left, 1 right, 2 forward, 3 pick up) from
    ``state``; the result as :func:`simulate_macro`'s."""
    x, y, d = state
    height, width = kinds.shape
    if not plan and task == "goto" and front_pos(x, y, d) in targets:
        return "success", state  # BabyAI checks after every step, a no-op one too
    for sub in plan:
        if sub == 0:
            d = (d - 1) % 4
        elif sub == 1:
            d = (d + 1) % 4
        elif sub == 2:
            fx, fy = front_pos(x, y, d)
            kind = kinds[fy, fx] if 0 <= fx < width and 0 <= fy < height else BLOCKED
            if kind == LAVA:
                return "fatal", (fx, fy, d)
            if kind == GOAL:
                if task == "reach" and (fx, fy) in targets:
                    return "success", (fx, fy, d)
                return "fatal", (fx, fy, d)
            if kind == FREE:
                x, y = fx, fy
                if task == "reach" and (x, y) in targets:
                    return "success", (x, y, d)
        elif sub == 3 and task == "pickup":
            return ("success" if front_pos(x, y, d) in targets else "fatal"), (x, y, d)
        if task == "goto" and front_pos(x, y, d) in targets:
            return "success", (x, y, d)
    return "moved", (x, y, d)


def _as_targets(target_pos: Any) -> frozenset[tuple[int, int]]:
    """One (x, y) or several of them, as a set of int pairs."""
    arr = np.asarray(target_pos, dtype=np.int64)
    if arr.ndim == 1:
        arr = arr[None, :]
    return frozenset((int(x), int(y)) for x, y in arr.reshape(-1, 2))


def minigrid_best_actions(
    grid: Any,
    agent_pos: Iterable[int],
    agent_dir: int,
    target_pos: Any,
    task: str,
    plans: tuple[tuple[int, ...], ...] = MACRO_PLANS,
) -> list[int]:
    """Every first macro of a shortest macro sequence that completes ``task``, in macro order.

    Args:
        grid: a MiniGrid ``Grid``, or its :func:`cell_kinds` array (faster when reused).
        agent_pos, agent_dir: the agent's cell and MiniGrid direction (0 east, 1 south, ...).
        target_pos: one (x, y) or a sequence of them (any target counts, as in BabyAI
            and Fetch where several objects can match the mission).
        task: ``goto``, ``pickup`` or ``reach`` (see the module docstring).

        plans: the action set (:data:`MACRO_PLANS`, or :data:`NATIVE_PLANS` for MiniGrid's
            native actions).

    Returns indices into the action set (:data:`MACRO_NAMES` by default); empty when no
    sequence succeeds.
    """
    return _search(grid, agent_pos, agent_dir, target_pos, task, plans)[1]


def minigrid_distance(
    grid: Any, agent_pos: Iterable[int], agent_dir: int, target_pos: Any, task: str,
    plans: tuple[tuple[int, ...], ...] = MACRO_PLANS,
) -> int:
    """Macros in the shortest sequence that completes ``task`` (the last one included), or -1.

    Arguments as :func:`minigrid_best_actions`.
    """
    return _search(grid, agent_pos, agent_dir, target_pos, task, plans)[0]


def _search(
    grid: Any, agent_pos: Iterable[int], agent_dir: int, target_pos: Any, task: str,
    plans: tuple[tuple[int, ...], ...] = MACRO_PLANS,
) -> tuple[int, list[int]]:
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, not {task!r}")
    kinds = grid if isinstance(grid, np.ndarray) else cell_kinds(grid)
    targets = _as_targets(target_pos)
    x, y = (int(v) for v in agent_pos)
    start: State = (x, y, int(agent_dir))
    # first[s]: the first macros of the shortest sequences that reach s (BFS layers).
    first: dict[State, frozenset[int]] = {start: frozenset()}
    frontier = [start]
    depth = 0
    while frontier:
        depth += 1
        winners: set[int] = set()
        layer: dict[State, set[int]] = {}
        for s in frontier:
            for m, plan in enumerate(plans):
                outcome, s2 = simulate_plan(kinds, s, plan, targets, task)
                firsts = {m} if s == start else first[s]
                if outcome == "success":
                    winners |= firsts
                elif outcome == "moved" and s2 not in first:
                    layer.setdefault(s2, set()).update(firsts)
        if winners:
            return depth, sorted(winners)
        for s2, firsts in layer.items():
            first[s2] = frozenset(firsts)
        frontier = list(layer)
    return -1, []


def env_task(env: Any) -> tuple[str, list[tuple[int, int]]]:
    """(task, target cells) of a reset MiniGrid/BabyAI env (``env.unwrapped``).

    BabyAI: from its instruction (``GoToInstr`` -> goto, ``PickupInstr`` -> pickup; the
    cells of the matching objects, never walls: BabyAI lets "go to a grey object" match a
    grey wall, which is no lesson worth teaching). MiniGrid GoToObject/GoToDoor: goto
    their ``target_pos`` (BabyAI's facing rule: those envs want a ``done`` action the
    macros lack). MiniGrid Fetch: pick up any object of ``targetType``/``targetColor``.
    Otherwise, a grid with a goal square: reach it. Raises ValueError for anything else.
    """
    env = getattr(env, "unwrapped", env)
    instrs = getattr(env, "instrs", None)
    if instrs is not None:
        kind = type(instrs).__name__
        if kind not in ("GoToInstr", "PickupInstr"):
            raise ValueError(f"no oracle for BabyAI instruction {kind}")
        # BabyAI matches "a grey object" against the grey walls too; we keep real objects.
        poss = [
            (int(p[0]), int(p[1]))
            for o, p in zip(instrs.desc.obj_set, instrs.desc.obj_poss, strict=True)
            if o.type != "wall" and (kind != "PickupInstr" or o.can_pickup())
        ]
        return ("goto" if kind == "GoToInstr" else "pickup"), poss
    if hasattr(env, "targetType") and hasattr(env, "targetColor"):  # MiniGrid Fetch
        return "pickup", [
            (x, y)
            for y in range(env.grid.height)
            for x in range(env.grid.width)
            if (o := env.grid.get(x, y)) is not None
            and (o.type, o.color) == (env.targetType, env.targetColor)
        ]
    if hasattr(env, "target_pos") and env.mission.startswith("go to"):
        return "goto", [(int(env.target_pos[0]), int(env.target_pos[1]))]
    goals = [
        (x, y)
        for y in range(env.grid.height)
        for x in range(env.grid.width)
        if (o := env.grid.get(x, y)) is not None and o.type == "goal"
    ]
    if goals:
        return "reach", goals
    raise ValueError(f"no oracle for mission {env.mission!r}")



def best_actions(env: Any) -> list[int]:
    """The oracle's optimal actions in a vlmagent env's current state, as indices into the
    env's action names (FrozenLake's four moves, the paper's macros or MiniGrid's native
    actions); empty where none succeeds."""
    u = env.unwrapped
    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
        row, col = divmod(int(u.s), u.desc.shape[1])
        return frozenlake_best_actions(u.desc, row, col)
    return minigrid_best_actions(*_minigrid_problem(env))


def _minigrid_problem(env: Any) -> tuple[Any, Any, int, list[tuple[int, int]], str,
                                         tuple[tuple[int, ...], ...]]:
    """The search's arguments for a MiniGrid env's current state, in its own actions."""
    u = env.unwrapped
    names = tuple(env.get_wrapper_attr("action_names"))
    plans = NATIVE_PLANS if names == NATIVE_MINIGRID_ACTIONS else MACRO_PLANS
    task, targets = env_task(u)
    return u.grid, u.agent_pos, u.agent_dir, targets, task, plans


def distance(env: Any) -> int:
    """Steps of the oracle's shortest success from a vlmagent env's current state, in the
    env's own actions (FrozenLake's moves, the paper's macros or MiniGrid's native
    actions; the last one included), or -1 where none succeeds: :func:`best_actions`'
    search, its length instead of its first steps."""
    u = env.unwrapped
    if hasattr(u, "desc") and hasattr(u, "s"):  # FrozenLake
        row, col = divmod(int(u.s), u.desc.shape[1])
        return int(frozenlake_distances(u.desc)[row, col])
    return minigrid_distance(*_minigrid_problem(env))
