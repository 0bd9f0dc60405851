"""Fast FrozenLake frames: numpy compositing of gymnasium's own tile sprites.

Gymnasium renders FrozenLake with pygame at about 200 frames/s, too slow for RL from
images. This module draws the same scene (ice, cracks, holes, start letter, goal flag,
grid lines, the agent) from the sprite PNGs gymnasium ships, cached per cell size: the
static map is composited once per map, and each frame is a copy of it with the agent
pasted on top. Cell boundaries are spread evenly, so any image size works without a
final resize.
"""

from __future__ import annotations

from functools import cache, lru_cache
from pathlib import Path

import numpy as np

GRID_LINE = np.array([180, 200, 230], dtype=np.uint8)


def _sprite_dir() -> Path:
    import gymnasium.envs.toy_text.frozen_lake as fl

    return Path(fl.__file__).parent / "img"


@cache
def _rgba(name: str) -> np.ndarray:
    from PIL import Image

    with Image.open(_sprite_dir() / name) as im:
        return np.asarray(im.convert("RGBA"))


@lru_cache(maxsize=256)
def _scaled(name: str, w: int, h: int) -> np.ndarray:
    """A sprite resized to (h, w), RGBA float32 in [0, 1] (read-only)."""
    from PIL import Image

    im = Image.fromarray(_rgba(name)).resize((max(1, w), max(1, h)), Image.BILINEAR)
    out = np.asarray(im, dtype=np.float32) / 255.0
    out.setflags(write=False)
    return out


def _blend(dst: np.ndarray, sprite: np.ndarray, y: int, x: int) -> None:
    """Alpha-blend an RGBA float sprite onto a uint8 RGB image at (y, x), clipped."""
    h, w = sprite.shape[:2]
    region = dst[y : y + h, x : x + w]
    sprite = sprite[: region.shape[0], : region.shape[1]]
    alpha = sprite[..., 3:4]
    region[...] = (sprite[..., :3] * 255.0 * alpha + region * (1.0 - alpha)).astype(np.uint8)


def _overlay_size(cell_w: int, cell_h: int, native: tuple[int, int]) -> tuple[int, int]:
    # Overlay art is drawn for a 64 px cell; keep its proportions.
    scale = min(cell_w, cell_h) / 64
    return max(1, round(native[0] * scale)), max(1, round(native[1] * scale))


class FrozenLakeRenderer:
    """Renders FrozenLake states to RGB arrays of shape (size, size, 3)."""

    def __init__(self, size: int = 224) -> None:
        self.size = int(size)
        self._map_key: bytes | None = None
        self._base: np.ndarray | None = None
        self._bounds: tuple[np.ndarray, np.ndarray] | None = None

    def _cell(self, row: int, col: int) -> tuple[int, int, int, int]:
        ys, xs = self._bounds
        return int(ys[row]), int(xs[col]), int(ys[row + 1] - ys[row]), int(xs[col + 1] - xs[col])

    def _build_base(self, desc: np.ndarray) -> np.ndarray:
        nrow, ncol = desc.shape
        self._bounds = (
            np.linspace(0, self.size, nrow + 1).round().astype(int),
            np.linspace(0, self.size, ncol + 1).round().astype(int),
        )
        img = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        for r in range(nrow):
            for c in range(ncol):
                y, x, h, w = self._cell(r, c)
                tile = desc[r, c]
                if tile == b"H":
                    img[y : y + h, x : x + w] = 0
                    _blend(img, _scaled("tile_hole.png", w, h), y, x)
                    continue
                _blend(img, _scaled("tile_ice.png", w, h), y, x)
                if tile == b"F" and (c * 3 + r * 5) % 7 < 2:
                    crack = ("tile_ice_crack_a.png", "tile_ice_crack_b.png")[(c * 3 + r * 5) % 7]
                    _blend(img, _scaled(crack, w, h), y, x)
                elif tile == b"S":
                    sw, sh = _overlay_size(w, h, (12, 20))
                    m = round(w * 0.06)
                    _blend(img, _scaled("letter_s.png", sw, sh), y + m, x + m)
                elif tile == b"G":
                    fw, fh = _overlay_size(w, h, (24, 32))
                    _blend(
                        img,
                        _scaled("goal_flag.png", fw, fh),
                        y + h - fh - round(h * 0.12),
                        x + (w - fw) // 2,
                    )
                    gw, gh = _overlay_size(w, h, (12, 20))
                    m = round(w * 0.06)
                    _blend(img, _scaled("letter_g.png", gw, gh), y + m, x + m)
        # 1 px cell borders, as gymnasium draws them.
        for r in range(nrow):
            for c in range(ncol):
                y, x, h, w = self._cell(r, c)
                img[y, x : x + w] = GRID_LINE
                img[y + h - 1, x : x + w] = GRID_LINE
                img[y : y + h, x] = GRID_LINE
                img[y : y + h, x + w - 1] = GRID_LINE
        return img

    def render(self, desc: np.ndarray, state: int) -> np.ndarray:
        """Frame for map ``desc`` (a (nrow, ncol) array of bytes) with the agent in ``state``."""
        key = desc.tobytes() + bytes(str(desc.shape), "ascii")
        if key != self._map_key:
            self._base = self._build_base(desc)
            self._map_key = key
        frame = self._base.copy()
        ncol = desc.shape[1]
        row, col = divmod(int(state), ncol)
        if desc[row, col] != b"H":  # an agent in a hole is hidden by the hole, as in gymnasium
            y, x, h, w = self._cell(row, col)
            aw, ah = _overlay_size(w, h, (40, 36))
            _blend(frame, _scaled("agent.png", aw, ah), y + (h - ah) // 2, x + (w - aw) // 2)
        return frame


class MiniGridRenderer:
    """MiniGrid full-grid frames, pixel for pixel what ``Grid.render`` draws without the
    view highlight, about 5x faster (``python bench/envs.py``).

    ``Grid.render`` visits every cell in Python each frame (about 0.4 ms for an 8x8 grid
    at 28 px a tile). The grid itself changes rarely (an object picked up, a door opened);
    the agent moves every step. So the frame without the agent is kept per grid state (the
    bytes of ``grid.encode()``, which also key MiniGrid's own tile cache) and each frame
    copies it and pastes the agent's cell, drawn by MiniGrid's ``Grid.render_tile``.
    """

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self._key: tuple | None = None
        self._background: np.ndarray | None = None

    def render(self, base) -> np.ndarray:
        from minigrid.core.grid import Grid

        grid = base.grid
        n = max(base.width, base.height)
        tile = -(-self.size // n)  # ceil: render at least as large, then shrink if needed
        key = (tile, grid.width, grid.height, grid.encode().tobytes())
        if key != self._key:
            self._background = grid.render(tile, (-1, -1), None, highlight_mask=None)
            self._key = key
        img = self._background.copy()
        x, y = (int(v) for v in base.agent_pos)
        img[y * tile:(y + 1) * tile, x * tile:(x + 1) * tile] = Grid.render_tile(
            grid.get(x, y), agent_dir=base.agent_dir, highlight=False, tile_size=tile)
        if img.shape[0] != self.size or img.shape[1] != self.size:
            from PIL import Image

            img = np.asarray(Image.fromarray(img).resize((self.size, self.size),
                                                         Image.BILINEAR))
        return img
