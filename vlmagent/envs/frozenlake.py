"""FrozenLake with a fresh random map at every reset.

Gymnasium's FrozenLakeEnv fixes its map at construction. The paper's variant scatters
the holes anew each episode, so this subclass draws a map in ``reset`` from the env's
seeded RNG (``generate_random_map``, p = 0.8 frozen) and rebuilds the (deterministic,
non-slippery) transition table. ``env.unwrapped`` stays a FrozenLakeEnv whose ``desc``,
``s`` and ``lastaction`` reflect the current map and state.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv, generate_random_map

# FrozenLake's native action order: 0 LEFT, 1 DOWN, 2 RIGHT, 3 UP.
FROZENLAKE_ACTIONS = ("move west", "move south", "move east", "move north")
#: (drow, dcol) of each action, in the order above.
FROZENLAKE_MOVES = ((0, -1), (1, 0), (0, 1), (-1, 0))


class RandomMapFrozenLake(FrozenLakeEnv):
    """Non-slippery FrozenLake, start top-left, goal bottom-right, new holes every reset."""

    def __init__(self, size: int = 8, p: float = 0.8, render_mode: str | None = None) -> None:
        self.size = int(size)
        self.p = float(p)
        super().__init__(
            render_mode=render_mode,
            desc=generate_random_map(self.size, self.p, seed=0),
            is_slippery=False,
        )

    def _set_map(self, desc: list[str]) -> None:
        self.desc = np.asarray(desc, dtype="c")
        n = self.size
        self.P = {}
        for s in range(n * n):
            r, c = divmod(s, n)
            here = self.desc[r, c]
            self.P[s] = {}
            for a, (dr, dc) in enumerate(FROZENLAKE_MOVES):
                if here in b"GH":
                    self.P[s][a] = [(1.0, s, 0, True)]
                    continue
                nr, nc = min(max(r + dr, 0), n - 1), min(max(c + dc, 0), n - 1)
                letter = self.desc[nr, nc]
                self.P[s][a] = [(1.0, nr * n + nc, float(letter == b"G"), bool(letter in b"GH"))]

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[int, dict[str, Any]]:
        # Seed the RNG first (super().reset does), draw the map from it, then place the agent.
        super().reset(seed=seed, options=options)
        map_seed = int(self.np_random.integers(0, 2**31 - 1))
        self._set_map(generate_random_map(self.size, self.p, seed=map_seed))
        self.s, self.lastaction = 0, None
        return 0, {"prob": 1.0}
