"""Environment contract: spaces, check_env, seeding, macros, rendering (every registered env)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from vlmagent.envs import ENVS, action_names, env_names, make_env, make_vec_env
from vlmagent.envs.wrappers import MACRO_ACTIONS
from vlmagent.errors import VlmAgentError

ALL = [*env_names(), "MiniGrid-Fetch-5x5-N2-v0"]


@pytest.fixture(params=ALL, ids=ALL)
def name(request) -> str:
    return request.param


def rollout(env: gym.Env, seed: int, actions: list[int]) -> list[tuple[bytes, str, float]]:
    obs, _ = env.reset(seed=seed)
    out = [(obs["image"].tobytes(), obs["text"], 0.0)]
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append((obs["image"].tobytes(), obs["text"], float(r)))
        if term or trunc:
            break
    return out


def test_check_env(name: str) -> None:
    check_env(make_env(name, image_size=64), skip_render_check=False)


def test_gym_ids_are_registered() -> None:
    for spec in ENVS.values():
        env = gym.make(spec.gym_id, image_size=32)
        obs, _ = env.reset(seed=0)
        assert obs["image"].shape == (32, 32, 3)


def test_observation_in_space_along_random_walk(name: str) -> None:
    env = make_env(name, image_size=48)
    rng = np.random.default_rng(0)
    obs, _ = env.reset(seed=1)
    for _ in range(60):
        assert env.observation_space.contains(obs), obs["text"]
        assert obs["image"].dtype == np.uint8 and obs["image"].shape == (48, 48, 3)
        obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            obs, _ = env.reset()


def test_seeded_determinism(name: str) -> None:
    acts = list(np.random.default_rng(3).integers(0, 4, size=25))
    a = rollout(make_env(name, image_size=64), 11, acts)
    b = rollout(make_env(name, image_size=64), 11, acts)
    assert a == b
    c = rollout(make_env(name, image_size=64), 12, acts)
    assert a[0] != c[0]  # another seed, another layout


def test_action_names(name: str) -> None:
    env = make_env(name, image_size=32)
    names = env.get_wrapper_attr("action_names")
    assert names == action_names(name)
    assert env.action_space.n == len(names)
    if name == "frozenlake":
        assert names == ["move west", "move south", "move east", "move north"]
    else:
        assert names == ["move forward", "pick up", "move left", "move right", "move back"]


def test_render_is_the_observation_image(name: str) -> None:
    env = make_env(name, image_size=64)
    obs, _ = env.reset(seed=0)
    frame = env.render()
    assert np.array_equal(frame, obs["image"])
    assert frame.std() > 0  # not a blank image


def test_image_size_option() -> None:
    for size in (32, 100, 224):
        obs, _ = make_env("MiniGrid-Fetch-5x5-N2-v0", image_size=size).reset(seed=0)
        assert obs["image"].shape == (size, size, 3)
        obs, _ = make_env("frozenlake", image_size=size).reset(seed=0)
        assert obs["image"].shape == (size, size, 3)


def test_frozenlake_map_drawn_from_reset_seed() -> None:
    env = make_env("frozenlake", image_size=32)
    base = env.unwrapped
    env.reset(seed=5)
    first = base.desc.copy()
    assert first.shape == (8, 8) and first[0, 0] == b"S" and first[7, 7] == b"G"
    assert (first == b"H").any()
    env.reset(seed=6)
    assert not np.array_equal(first, base.desc)
    env.reset(seed=5)
    assert np.array_equal(first, base.desc)
    assert base.s == 0


def test_frozenlake_dynamics_and_rewards() -> None:
    env = make_env("frozenlake", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    # Replace the map by a known one: a corridor to the goal along the top row and right column.
    desc = ["SFFFFFFF", *["HHHHHHHF"] * 6, "HHHHHHHG"]
    base._set_map(desc)
    base.s = 0
    _, r, term, _, _ = env.step(3)  # north into the wall: stay
    assert base.s == 0 and r == 0 and not term
    for _ in range(7):
        env.step(2)  # east
    for _ in range(7):
        obs, r, term, trunc, _ = env.step(1)  # south
    assert (r, term, trunc) == (1.0, True, False)
    env.reset(seed=0)
    base._set_map(desc)
    base.s = 0
    obs, r, term, _, _ = env.step(1)  # south into a trap
    assert (r, term) == (0.0, True)
    assert "a trap right under me" in obs["text"]


def test_frozenlake_truncates_after_100_steps() -> None:
    env = make_env("frozenlake", image_size=32)
    env.reset(seed=0)
    for t in range(1, 101):
        _, _, term, trunc, _ = env.step(3)  # push against the north wall forever
        assert not term
        assert trunc == (t == 100)


def test_unwrapped_is_the_real_env() -> None:
    from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv
    from minigrid.minigrid_env import MiniGridEnv

    assert isinstance(make_env("frozenlake").unwrapped, FrozenLakeEnv)
    env = make_env("fetch", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    assert isinstance(base, MiniGridEnv)
    assert base.mission and base.carrying is None and base.grid is not None
    assert base.max_steps == 320


# ---------------------------------------------------------------- macros


def test_macro_counts_one_step_and_truncates_on_macros() -> None:
    env = make_env("MiniGrid-Fetch-5x5-N2-v0", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    back = list(MACRO_ACTIONS).index("move back")
    left = list(MACRO_ACTIONS).index("move left")
    for t in range(1, base.max_steps + 1):
        _, _, term, trunc, _ = env.step(back if t % 2 else left)
        assert base.step_count == t
        if term:
            pytest.skip("random layout ended the episode early")
        assert trunc == (t == base.max_steps)


def _place_agent(base, pos, direction) -> None:
    base.agent_pos = np.array(pos)
    base.agent_dir = direction


def test_macro_success_mid_macro_is_kept() -> None:
    """GoToRedBallGrey succeeds when facing the red ball after ANY action: a turn inside a
    macro can succeed, and the macro must stop there with the one-step reward."""
    env = make_env("gotoredballgrey", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    ball = next(
        o for o in base.grid.grid if o is not None and o.type == "ball" and o.color == "red"
    )
    bx, by = (int(v) for v in ball.cur_pos)
    # Stand next to the ball with it on the agent's left (first free side).
    sides = (((bx, by + 1), 0), ((bx, by - 1), 2), ((bx - 1, by), 3), ((bx + 1, by), 1))
    pos, facing = next(side for side in sides if base.grid.get(*side[0]) is None)
    _place_agent(base, pos, facing)
    base.step_count = 3
    _, r, term, trunc, _ = env.step(list(MACRO_ACTIONS).index("move back"))  # turn, turn, forward
    assert term and not trunc
    assert r == pytest.approx(1 - 0.9 * 4 / base.max_steps)
    assert base.agent_dir == (facing - 1) % 4  # stopped after the first turn
    assert tuple(base.agent_pos) == pos


def test_macro_reward_counts_macros_on_reaching_the_goal() -> None:
    env = make_env("MiniGrid-Empty-5x5-v0", image_size=32)
    env.reset(seed=0)
    base = env.unwrapped
    # Agent at (1,1) facing east, goal at (3,3): forward to (2,1), "move right" (turn south,
    # forward) to (2,2), forward to (2,3), "move left" (turn east, forward) onto the goal:
    # 4 macros, 6 native actions.
    names = list(MACRO_ACTIONS)
    assert tuple(base.agent_pos) == (1, 1) and base.agent_dir == 0
    rewards = [env.step(names.index(a))[1] for a in ("move forward", "move right", "move forward")]
    _, r, term, _, _ = env.step(names.index("move left"))
    assert rewards == [0, 0, 0] and term
    assert r == pytest.approx(1 - 0.9 * 4 / base.max_steps)


def test_native_actions_option() -> None:
    env = make_env("fetch", actions="native", image_size=32)
    assert env.action_space.n == 7
    assert env.get_wrapper_attr("action_names")[:3] == ["turn left", "turn right", "move forward"]
    obs, _ = env.reset(seed=0)
    assert obs["text"].startswith("Possible game actions are: turn left, turn right, move forward,")


# ---------------------------------------------------------------- vector envs, errors


def test_make_vec_env_batches_image_and_text() -> None:
    venv = make_vec_env("fetch", 3, image_size=32)
    obs, _ = venv.reset(seed=0)
    assert obs["image"].shape == (3, 32, 32, 3)
    assert len(obs["text"]) == 3 and all(isinstance(t, str) for t in obs["text"])
    obs, *_ = venv.step(np.zeros(3, dtype=np.int64))
    assert obs["image"].shape == (3, 32, 32, 3)


@pytest.mark.parametrize(
    "kwargs",
    [{"name": "nope"}, {"name": "fetch", "actions": "bogus"}, {"name": "fetch", "image_size": 2}],
    ids=["unknown-env", "bad-actions", "tiny-image"],
)
def test_bad_options_raise_user_errors(kwargs) -> None:
    name = kwargs.pop("name")
    with pytest.raises(VlmAgentError):
        make_env(name, **kwargs)


def test_unknown_env_message_lists_known_names() -> None:
    with pytest.raises(VlmAgentError, match="frozenlake, fetch, gotoredballgrey"):
        make_env("frozen")


@pytest.mark.parametrize("env_id", ["fetch", "gotoredballgrey", "MiniGrid-DoorKey-5x5-v0",
                                    "BabyAI-Pickup-v0"])
@pytest.mark.parametrize("size", [224, 100])
def test_fast_minigrid_frames_equal_minigrids_own_render(env_id, size):
    """The frames the env gives (MiniGridRenderer: the background kept per grid state, the
    agent's cell pasted) are MiniGrid's Grid.render pixel for pixel, over random walks
    that pick things up and open doors."""
    from vlmagent.envs.wrappers import minigrid_frame

    env = make_env(env_id, image_size=size, actions="native")
    rng = np.random.default_rng(0)
    frames = 0
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        for _ in range(40):
            assert np.array_equal(obs["image"], minigrid_frame(env.unwrapped, size))
            frames += 1
            obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
            if term or trunc:
                break
    assert frames > 40
