"""Environment throughput: vlmagent's image+text envs against the raw baselines, side by side.

- frozenlake: steps/s of step + describe + render (224x224) with vlmagent's numpy renderer,
  against gymnasium's pygame ``render()`` of the same env (target: >= 2,000 steps/s).
- fetch: steps/s of vlmagent's Fetch (macros, 224x224 full-grid image, description)
  against MiniGrid's own ``RGBImgObsWrapper`` at the same image size (tile 28 -> 224 px)
  on native random actions (target: ratio >= 0.5).

- minigrid frames: frames/s of ``MiniGridRenderer`` (the frame without the agent kept per
  grid state) against MiniGrid's own ``Grid.render`` on the same Fetch states (224 px).

Run: ``python bench/envs.py [--steps N]``; the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import gymnasium as gym
import numpy as np

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def rate(env: gym.Env, steps: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    n = env.action_space.n
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(n)))
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()

    import minigrid  # noqa: F401
    from minigrid.wrappers import RGBImgObsWrapper

    from vlmagent.envs import make_env

    ours_fl = rate(make_env("frozenlake", image_size=224), args.steps)

    class PygameFrames(gym.Wrapper):
        def step(self, a):
            out = self.env.step(a)
            self.env.render()
            return out

    pygame_fl = rate(
        PygameFrames(
            gym.make("FrozenLake-v1", map_name="8x8", is_slippery=False, render_mode="rgb_array")
        ),
        max(200, args.steps // 10),
    )
    ours_fetch = rate(make_env("fetch", image_size=224), args.steps)
    raw_fetch = rate(
        RGBImgObsWrapper(gym.make("MiniGrid-Fetch-8x8-N3-v0"), tile_size=28), args.steps
    )

    from vlmagent.envs.render import MiniGridRenderer

    walk = gym.make("MiniGrid-Fetch-8x8-N3-v0").unwrapped
    walk.reset(seed=0)
    rng = np.random.default_rng(0)
    renderer = MiniGridRenderer(224)
    tile = -(-224 // max(walk.width, walk.height))
    ours_s = theirs_s = 0.0
    frames = max(200, args.steps // 5)
    for _ in range(frames):  # the same state for both, interleaved
        _, _, term, trunc, _ = walk.step(int(rng.integers(3)))  # turns and forward
        if term or trunc:
            walk.reset()
        t0 = time.perf_counter()
        renderer.render(walk)
        t1 = time.perf_counter()
        walk.grid.render(tile, walk.agent_pos, walk.agent_dir, highlight_mask=None)
        ours_s += t1 - t0
        theirs_s += time.perf_counter() - t1

    result = {
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "frozenlake_steps_per_s": round(ours_fl, 1),
        "frozenlake_pygame_steps_per_s": round(pygame_fl, 1),
        "frozenlake_speedup_vs_pygame": round(ours_fl / pygame_fl, 2),
        "frozenlake_target_met": ours_fl >= 2000,
        "fetch_steps_per_s": round(ours_fetch, 1),
        "fetch_raw_rgbimg_steps_per_s": round(raw_fetch, 1),
        "fetch_ratio_vs_raw": round(ours_fetch / raw_fetch, 3),
        "fetch_target_met": ours_fetch / raw_fetch >= 0.5,
        "minigrid_frames_per_s": round(frames / ours_s, 1),
        "minigrid_grid_render_frames_per_s": round(frames / theirs_s, 1),
        "minigrid_frame_speedup": round(theirs_s / ours_s, 2),
    }
    print(f"frozenlake: {ours_fl:,.0f} steps/s (pygame render: {pygame_fl:,.0f})")
    print(f"fetch:      {ours_fetch:,.0f} steps/s (raw RGBImgObsWrapper: {raw_fetch:,.0f})")
    print(f"frames:     {frames / ours_s:,.0f} frames/s (Grid.render: {frames / theirs_s:,.0f})")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
