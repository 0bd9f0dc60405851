"""Pretraining corpus: oracle optimality (hand maps and real envs), determinism, the
forbidden-env rule, and answers that agree with the scene description."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Door, Goal, Key, Lava

from vlmagent.answers import instruction, parse_answer
from vlmagent.envs import ENVS
from vlmagent.envs.frozenlake import FROZENLAKE_ACTIONS, RandomMapFrozenLake
from vlmagent.envs.wrappers import MacroActions, quiet_reset
from vlmagent.errors import VlmAgentError
from vlmagent.pretrain import grey_room  # noqa: F401  (registers vlmagent/GoToAmongGrey-v0)
from vlmagent.pretrain.corpus import (
    DEFAULT_SOURCE_WEIGHTS,
    TASK_NAMES,
    CorpusConfig,
    action_label_counts,
    forbidden_reason,
    generate_corpus,
    iter_corpus,
    parse_action_answer,
    seen_things,
)
from vlmagent.pretrain.oracle import (
    BLOCKED,
    FREE,
    GOAL,
    LAVA,
    MACRO_NAMES,
    cell_kinds,
    env_task,
    frozenlake_best_actions,
    frozenlake_distances,
    frozenlake_trap_moves,
    minigrid_best_actions,
    minigrid_distance,
    simulate_macro,
)
from vlmagent.prompts import DEFAULT_STATE_TEMPLATE

W, S, E, N = range(4)  # FrozenLake actions
FWD, PICK, LEFT, RIGHT, BACK = (MACRO_NAMES.index(n) for n in (
    "move forward", "pick up", "move left", "move right", "move back"))
EAST, SOUTH, WEST, NORTH = range(4)  # MiniGrid directions


@pytest.fixture(scope="module")
def corpus():
    return generate_corpus(3000, seed=11)


# ---------------------------------------------------------------------------- FrozenLake oracle


def test_frozenlake_tie_between_two_shortest_paths() -> None:
    assert frozenlake_best_actions(["SF", "FG"], 0, 0) == [S, E]
    assert frozenlake_best_actions(["SFF", "FHF", "FFG"], 0, 0) == [S, E]


def test_frozenlake_detour_around_holes() -> None:
    m = ["SFFF",
         "HHHF",
         "GFFF"]
    dist = frozenlake_distances(m)
    assert dist[0, 0] == 8 and dist[2, 0] == 0 and dist[1, 0] == -1
    assert frozenlake_best_actions(m, 0, 0) == [E]  # the only way round is east first
    assert frozenlake_best_actions(m, 0, 3) == [S]
    assert frozenlake_best_actions(m, 2, 3) == [W]
    assert frozenlake_best_actions(m, 2, 0) == []  # on the goal
    assert frozenlake_best_actions(m, 1, 1) == []  # in a hole


def test_frozenlake_unreachable_goal_and_trap_moves() -> None:
    m = ["FHF",
         "HFH",
         "FHG"]
    assert frozenlake_best_actions(m, 1, 1) == []
    assert frozenlake_trap_moves(m, 1, 1) == [W, S, E, N]
    assert frozenlake_trap_moves(m, 0, 0) == [S, E]  # the map edge is a wall, not a trap
    assert frozenlake_trap_moves(["SF", "FG"], 0, 0) == []


@pytest.mark.parametrize("size", [4, 6, 9])
def test_frozenlake_oracle_solves_the_real_env_in_the_shortest_time(size: int) -> None:
    env = RandomMapFrozenLake(size=size)
    rng = np.random.default_rng(size)
    for seed in range(25):
        s, _ = env.reset(seed=seed)
        base = env.unwrapped
        need = int(frozenlake_distances(base.desc)[0, 0])
        t, term = 0, False
        while not term and t < 200:
            best = frozenlake_best_actions(base.desc, *divmod(int(s), size))
            s, r, term, _, _ = env.step(int(rng.choice(best)))
            t += 1
        assert r == 1.0 and t == need


# ---------------------------------------------------------------------------- MiniGrid oracle


def room(n: int = 5) -> Grid:
    g = Grid(n, n)
    g.wall_rect(0, 0, n, n)
    return g


def test_cell_kinds() -> None:
    g = room()
    g.set(1, 1, Ball("red"))
    g.set(2, 1, Door("blue", is_open=True))
    g.set(3, 1, Door("blue"))
    g.set(1, 2, Lava())
    g.set(2, 2, Goal())
    k = cell_kinds(g)
    assert k[0, 0] == BLOCKED and k[1, 1] == BLOCKED and k[1, 3] == BLOCKED
    assert k[1, 2] == FREE and k[3, 3] == FREE
    assert k[2, 1] == LAVA and k[2, 2] == GOAL


def test_goto_succeeds_on_the_turn_inside_a_macro_pickup_needs_the_whole_macro() -> None:
    g = room()
    g.set(2, 1, Ball("red"))  # north of the agent = on its left when it faces east
    # goto: "move left" and "move back" both turn left first, and that turn already faces it.
    assert minigrid_best_actions(g, (2, 2), EAST, (2, 1), "goto") == [LEFT, BACK]
    assert minigrid_distance(g, (2, 2), EAST, (2, 1), "goto") == 1
    # pickup: "move left" ends facing it (forward is blocked by the ball); "move back" walks away.
    assert minigrid_best_actions(g, (2, 2), EAST, (2, 1), "pickup") == [LEFT]
    assert minigrid_distance(g, (2, 2), EAST, (2, 1), "pickup") == 2


def test_facing_the_target() -> None:
    g = room()
    g.set(3, 2, Key("yellow"))
    assert minigrid_best_actions(g, (2, 2), EAST, (3, 2), "pickup") == [PICK]
    # GoTo: a blocked forward and a pick up both leave the agent facing it.
    assert minigrid_best_actions(g, (2, 2), EAST, (3, 2), "goto") == [FWD, PICK]


def test_pickup_facing_a_distractor_is_never_chosen() -> None:
    g = room()
    g.set(3, 2, Key("yellow"))  # distractor right ahead
    g.set(1, 2, Key("red"))  # the target, behind
    best = minigrid_best_actions(g, (2, 2), EAST, [(1, 2)], "pickup")
    assert best == [BACK]  # turning round already faces it; then pick up
    assert simulate_macro(cell_kinds(g), (2, 2, EAST), PICK, frozenset({(1, 2)}), "pickup")[0] == (
        "fatal")


def test_forward_moves_then_stops_at_objects_and_walls() -> None:
    g = room()
    g.set(3, 1, Ball("red"))
    k = cell_kinds(g)
    assert simulate_macro(k, (1, 1, EAST), FWD) == ("moved", (2, 1, EAST))
    assert simulate_macro(k, (2, 1, EAST), FWD) == ("moved", (2, 1, EAST))  # bump
    assert simulate_macro(k, (1, 1, EAST), LEFT) == ("moved", (1, 1, NORTH))  # turn, wall
    assert simulate_macro(k, (1, 1, EAST), BACK) == ("moved", (1, 1, WEST))
    assert simulate_macro(k, (1, 1, EAST), RIGHT) == ("moved", (1, 2, SOUTH))
    assert minigrid_best_actions(g, (1, 1), EAST, (3, 1), "goto") == [FWD]


def test_never_into_lava_and_several_targets() -> None:
    g = room(6)
    g.set(2, 1, Lava())
    g.set(4, 1, Ball("red"))
    k = cell_kinds(g)
    assert simulate_macro(k, (1, 1, EAST), FWD, frozenset({(4, 1)}), "goto")[0] == "fatal"
    assert FWD not in minigrid_best_actions(g, (1, 1), EAST, (4, 1), "goto")
    # A second matching ball right ahead of the agent makes it the nearest target.
    g.set(1, 2, Ball("red"))
    assert minigrid_best_actions(g, (1, 1), SOUTH, [(4, 1), (1, 2)], "goto") == [FWD, PICK]


def test_reach_the_goal_square() -> None:
    g = room()
    g.set(3, 3, Goal())
    assert minigrid_best_actions(g, (3, 1), SOUTH, (3, 3), "reach") == [FWD]
    assert minigrid_distance(g, (3, 1), SOUTH, (3, 3), "reach") == 2
    # Another task never walks onto a goal square (that ends the episode).
    g.set(3, 2, Goal())
    g.set(1, 3, Ball("red"))
    assert FWD not in minigrid_best_actions(g, (3, 1), SOUTH, (1, 3), "goto")


ORACLE_ENVS = [
    "BabyAI-GoToObj-v0",
    "BabyAI-GoToLocal-v0",
    "BabyAI-PickupDist-v0",
    "BabyAI-PickupLoc-v0",
    "MiniGrid-Empty-Random-6x6-v0",
    "vlmagent/GoToAmongGrey-v0",
]


@pytest.mark.parametrize("env_id", ORACLE_ENVS, ids=ORACLE_ENVS)
def test_minigrid_oracle_solves_the_real_env_in_the_shortest_time(env_id: str) -> None:
    env = MacroActions(gym.make(env_id))
    base = env.unwrapped
    rng = np.random.default_rng(0)
    episodes, solved = 100, 0
    for seed in range(episodes):
        quiet_reset(env, seed=1000 + seed)
        task, targets = env_task(base)
        kinds = cell_kinds(base.grid)
        need = minigrid_distance(kinds, base.agent_pos, base.agent_dir, targets, task)
        t, r = 0, 0.0
        while need > 0:
            best = minigrid_best_actions(kinds, base.agent_pos, base.agent_dir, targets, task)
            _, r, term, trunc, _ = env.step(int(rng.choice(best)))
            t += 1
            if term or trunc:
                break
        if r > 0:
            solved += 1
            assert t == need  # the simulated macros match the env's, step for step
    rate = solved / episodes
    print(f"{env_id}: oracle success {rate:.3f}")
    # PickupDist sometimes walls its target in with other objects (about 2 in 100).
    assert rate >= 0.95


# ---------------------------------------------------------------------------- corpus


def test_deterministic_and_prefix_stable() -> None:
    a = generate_corpus(120, seed=3)
    b = generate_corpus(120, seed=3)
    c = list(iter_corpus(60, seed=3))
    d = generate_corpus(120, seed=4)

    def key(s):
        return (s.image.tobytes(), s.prompt, s.answer, s.task, s.source, s.size)

    assert [key(s) for s in a] == [key(s) for s in b]
    assert [key(s) for s in c] == [key(s) for s in a[:60]]
    assert [key(s) for s in d] != [key(s) for s in a]


def test_samples_are_well_formed(corpus) -> None:
    assert len(corpus) == 3000
    for s in corpus:
        assert s.image.dtype == np.uint8 and s.image.shape == (32, 32, 3)
        assert "<image>" not in s.prompt and s.prompt and s.answer
    assert set(Counter(s.task for s in corpus)) == {
        t for t in TASK_NAMES if CorpusConfig().task_weights.get(t, 0) > 0}
    assert Counter(s.task for s in corpus).most_common(1)[0][0] == "action"
    assert generate_corpus(4, seed=0, image_size=48)[0].image.shape == (48, 48, 3)


BENCHMARK_LIKE = [
    "MiniGrid-Fetch-5x5-N2-v0",
    "MiniGrid-Fetch-6x6-N2-v0",
    "MiniGrid-Fetch-8x8-N3-v0",
    "BabyAI-GoToRedBall-v0",
    "BabyAI-GoToRedBallGrey-v0",
    "BabyAI-GoToRedBallNoDists-v0",
    "frozenlake-8x8",
    "frozenlake",
    "fetch",
    "gotoredballgrey",
    *(spec.gym_id for spec in ENVS.values()),
]


def test_no_benchmark_scene_ever(corpus) -> None:
    for name in BENCHMARK_LIKE:
        assert forbidden_reason(name) is not None, name
    assert forbidden_reason("frozenlake-9x9") is None and forbidden_reason("BabyAI-GoToLocal-v0") is None
    for s in corpus:
        assert forbidden_reason(s.source, s.size) is None, s.source
        assert s.source in DEFAULT_SOURCE_WEIGHTS
        m = re.fullmatch(r"frozenlake-(\d+)x\1", s.source)
        if m:
            assert s.size == int(m.group(1)) != 8
        else:
            assert s.source in gym.registry and s.size == gym.make(s.source).unwrapped.width
    for spec in ENVS.values():  # also the ids underneath the benchmark names
        assert spec.base_id is None or forbidden_reason(spec.base_id) is not None
    for bad in ("MiniGrid-Fetch-5x5-N2-v0", "BabyAI-GoToRedBallNoDists-v0", "frozenlake-8x8"):
        with pytest.raises(VlmAgentError, match="forbidden"):
            generate_corpus(1, seed=0, config=CorpusConfig(source_weights={bad: 1.0}))


def test_the_grey_room_is_never_go_to_red_ball_grey() -> None:
    """vlmagent/GoToAmongGrey-v0: every scene one colored target that is not a red ball,
    seven grey distractors, an 8x8 room; its samples' missions name the target."""

    env = gym.make(grey_room.ENV_ID).unwrapped
    targets = set()
    for seed in range(200):
        quiet_reset(env, seed=seed)
        objs = [o for o in env.grid.grid if o is not None and o.type in ("ball", "box", "key")]
        colored = [o for o in objs if o.color != "grey"]
        assert len(objs) == 8 and len(colored) == 1 and env.width == 8
        target = (colored[0].type, colored[0].color)
        assert target != ("ball", "red") and env.mission == f"go to the {target[1]} {target[0]}"
        targets.add(target)
    assert len(targets) == 14  # every other kind and color
    samples = generate_corpus(30, seed=0, config=CorpusConfig(
        source_weights={grey_room.ENV_ID: 1.0}))
    assert {s.source for s in samples} == {grey_room.ENV_ID}
    assert all("red ball" not in s.description.split("\n")[0] for s in samples)


def test_bad_config_is_a_user_error() -> None:
    with pytest.raises(VlmAgentError, match="unknown corpus tasks"):
        generate_corpus(1, seed=0, config=CorpusConfig(task_weights={"dance": 1.0}))
    with pytest.raises(VlmAgentError, match="unknown corpus source"):
        generate_corpus(1, seed=0, config=CorpusConfig(source_weights={"BabyAI-Nope-v0": 1.0}))
    with pytest.raises(VlmAgentError, match="write frozenlake-NxN"):
        generate_corpus(1, seed=0, config=CorpusConfig(source_weights={"frozenlake-4x5": 1.0}))
    with pytest.raises(VlmAgentError, match="no task"):
        generate_corpus(5, seed=0, config=CorpusConfig(
            source_weights={"BabyAI-GoToObjS4-v0": 1}, task_weights={"trap": 1}))
    with pytest.raises(VlmAgentError, match="no oracle"):
        generate_corpus(5, seed=0, config=CorpusConfig(source_weights={"BabyAI-PutNextS4N1-v0": 1}))


def test_action_samples_use_the_paper_prompt_and_a_sound_action(corpus) -> None:
    for s in corpus:
        if s.task != "action":
            continue
        assert s.prompt == DEFAULT_STATE_TEMPLATE.format(s.description)
        action = parse_action_answer(s.answer)
        assert action in s.best_actions
        things = seen_things(s.description)
        if s.source.startswith("frozenlake"):
            assert action in FROZENLAKE_ACTIONS
            # Never into a described trap or wall.
            d = action.split()[1]
            assert ("a trap", f"1 step to my {d}") not in things
            assert ("a wall", f"1 step to my {d}") not in things
        else:
            assert action in MACRO_NAMES
            mission = re.search(r"My mission is: (.*)\.\n", s.description).group(1)
            ahead = [t for t, w in things if w == "1 step ahead of me"]
            if action == "pick up":
                # Only ever the object the mission names, right ahead of the agent.
                assert len(ahead) == 1 and " wall" not in ahead[0]
                wanted = re.search(r"\b(?:a|the) ((?:\w+ )?(?:key|ball|box|object))\b", mission)
                assert all(w in ahead[0].split() for w in wanted.group(1).split() if w != "object")


def test_action_labels_are_not_degenerate(corpus) -> None:
    fl, mg = Counter(), Counter()
    for source, counts in action_label_counts(corpus).items():
        (fl if source.startswith("frozenlake") else mg).update(counts)
    for counts, names in ((fl, FROZENLAKE_ACTIONS), (mg, MACRO_NAMES)):
        total = sum(counts.values())
        assert set(counts) == set(names)
        assert min(counts.values()) / total >= 0.04, counts
        assert max(counts.values()) / total <= 0.45, counts


def test_spatial_trap_closer_and_caption_answers_agree_with_the_description(corpus) -> None:
    checked = Counter()
    for s in corpus:
        things = seen_things(s.description)
        q = s.prompt.splitlines()[-1]
        if s.task == "caption":
            assert s.answer.startswith("I see:") and s.answer in s.description
        elif s.task == "trap":
            dirs = [a.split()[1] for a in FROZENLAKE_ACTIONS]
            named = [f"move {d}" for d in dirs if ("a trap", f"1 step to my {d}") in things]
            assert s.answer == (", ".join(named) or "none")
        elif s.task == "closer":
            names = FROZENLAKE_ACTIONS if s.source.startswith("frozenlake") else MACRO_NAMES
            assert s.answer[:-1].lower() in names and s.answer[:-1].lower() != "pick up"
            assert s.answer[:-1].lower() in s.best_actions and "pick up" not in s.best_actions
        elif s.task == "spatial":
            if m := re.fullmatch(r"Where is (.+)\?", q):
                if (n := re.fullmatch(r"I don't see (a .+)\.", s.answer)):
                    assert n.group(1) not in [t for t, _ in things]
                else:
                    thing, where = re.fullmatch(r"(.+?) is (.+)\.", s.answer).groups()
                    assert thing.lower() == m.group(1)
                    matches = [t for t, w in things if w == where and
                               re.sub(r"^(a|an) ", "the ", t) == m.group(1)]
                    assert len(matches) == 1
            elif m := re.fullmatch(r"What is (1 step .+)\?", q):
                here = [t for t, w in things if w == m.group(1)]
                assert s.answer == (here[0][0].upper() + here[0][1:] + "." if here else "Nothing.")
            else:
                m = re.fullmatch(r"Is there a (\w+) (1 step .+)\?", q)
                kind, where = m.groups()
                yes = any(t.endswith(kind) and w == where for t, w in things)
                assert s.answer.startswith("Yes" if yes else "No")
            checked[q.split()[0]] += 1
    assert checked["Where"] > 50 and checked["What"] > 50 and checked["Is"] > 20


def test_pickup_missions_are_paraphrased_but_keep_their_object(corpus) -> None:
    missions = Counter()
    for s in corpus:
        if s.source.startswith("BabyAI-Pickup"):
            mission = re.search(r"My mission is: (.*)\.\n", s.description).group(1)
            verb = re.match(r"(.*?) (a|the) ", mission).group(1)
            missions[verb] += 1
    assert missions["pick up"] > 0 and len(missions) >= 6


CORPUS_MODULES = ("corpus", "corpus_config", "scene_text", "frozenlake_scenes", "minigrid_scenes",
                  "grey_room")


@pytest.mark.parametrize("module", CORPUS_MODULES)
def test_corpus_modules_do_not_import_torch(module: str) -> None:
    code = f"import sys, vlmagent.pretrain.{module}; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_generate_samples_are_the_generating_prompt_and_a_valid_optimal_answer(corpus) -> None:
    seen = Counter()
    for s in corpus:
        if s.task != "generate":
            continue
        names = FROZENLAKE_ACTIONS if s.source.startswith("frozenlake") else MACRO_NAMES
        assert s.prompt == f"{DEFAULT_STATE_TEMPLATE.format(s.description)} {instruction(names)}"
        parsed = parse_answer(s.answer, names)
        assert parsed.valid and names[parsed.action] in s.best_actions
        thought = re.fullmatch(r"<think>(.*)</think><answer>.*</answer>", s.answer).group(1)
        things = seen_things(s.description)
        # Every sentence of the reasoning is read off the description.
        for sentence in re.findall(r"[^.]+\.", thought):
            sentence = sentence.strip()
            if m := re.fullmatch(r"(?:The|A|An) (.+?) is (\d+ steps? [^,]+?)(?:, not .+)?\.",
                                 sentence):
                thing, where = m.groups()
                assert any(t.split(" ", 1)[1] == thing and w == where for t, w in things), sentence
                seen["located"] += 1
            else:
                m = re.fullmatch(r"I don't see the (.+)\.", sentence)
                assert m is not None, sentence
                want = [w for w in m.group(1).split() if w != "object"]
                assert not any(all(w in t.split() for w in want) for t, _ in things), sentence
                seen["absent"] += 1
    assert seen["located"] > 50 and seen["absent"] > 0


def test_trap_conclusions_name_the_move_each_adjacent_trap_rules_out(corpus) -> None:
    weights = {**CorpusConfig().task_weights, "generate": 0.6}
    config = CorpusConfig(task_weights=weights, trap_conclusions=True,
                          source_weights={"frozenlake-6x6": 1.0})
    concluded = 0
    for s in generate_corpus(400, seed=5, config=config):
        if s.task != "generate":
            continue
        thought = re.fullmatch(r"<think>(.*)</think><answer>(.*)</answer>", s.answer)
        traps = [w.removeprefix("1 step to my ") for t, w in seen_things(s.description)
                 if t == "a trap"]
        said = re.findall(r"A trap is 1 step to my (\w+), so I don't move (\w+)\.",
                          thought.group(1))
        assert [a for a, _ in said] == traps and all(a == b for a, b in said)
        assert thought.group(2) not in {f"move {d}" for d in traps}
        concluded += len(said)
    assert concluded > 20
    # Off by default (bundled model v5's corpus): no sample of the shared corpus concludes.
    assert not any("I don't move" in s.answer for s in corpus)


def test_compare_answers_name_the_object_ahead() -> None:
    weights = {**CorpusConfig().task_weights, "compare": 0.3}  # off by default
    corpus = generate_corpus(1500, seed=5, config=CorpusConfig(task_weights=weights))
    answers = Counter()
    for s in corpus:
        if s.task != "compare":
            continue
        ahead = [t for t, w in seen_things(s.description) if w == "1 step ahead of me"]
        assert len(ahead) == 1
        obj = ahead[0].split(" ", 1)[1]
        mission = re.search(r"My mission is: (.*)\.\n", s.description).group(1)
        if s.answer.startswith("Yes"):
            assert s.answer == f"Yes, the {obj} is 1 step ahead of me."
            # The mission's object words are all in the one ahead.
            wanted = re.search(r"\b(?:a|the) ((?:\w+ )?(?:key|ball|box|object))\b", mission)
            assert all(w in obj.split() for w in wanted.group(1).split() if w != "object")
        else:
            assert re.fullmatch(rf"No, an? {obj} is 1 step ahead of me, not the .+\.", s.answer)
        answers[s.answer.split(",")[0]] += 1
    assert answers["Yes"] > 10 and answers["No"] > 10


def test_value_targets_fall_with_the_distance_to_success(corpus) -> None:
    for s in corpus:
        assert (s.value is not None) == (s.task == "action")
        if s.value is not None:
            assert 0.0 <= s.value <= 1.0
    from vlmagent.pretrain.corpus import _Generator

    gen = _Generator(CorpusConfig(value_gamma=0.9, value_rho=0.5), 32)
    assert gen._value(1, None) == 1.0 and gen._value(3, None) == pytest.approx(0.45 ** 2)
    assert gen._value(2, 10) == pytest.approx(0.45 * (1 - 0.9 * 2 / 10))
    assert gen._value(0, None) == 0.0 and gen._value(-1, 64) == 0.0


@pytest.mark.parametrize("env_name", ["frozenlake", "fetch", "gotoredballgrey"])
def test_oracle_distance_counts_down_along_the_oracles_path(env_name: str) -> None:
    """oracle.distance on a benchmark env (the critic benchmark's target): following the
    oracle's best actions, it falls by one per step and reaches 1 on the step that
    succeeds."""
    from vlmagent.envs import make_env
    from vlmagent.pretrain import oracle

    env = make_env(env_name)
    rng = np.random.default_rng(0)
    solved = 0
    for seed in range(8):
        quiet_reset(env, seed=seed)
        d = oracle.distance(env)
        if d < 0:
            continue
        while True:
            _, r, term, trunc, _ = env.step(int(rng.choice(oracle.best_actions(env))))
            if term or trunc:
                break
            assert oracle.distance(env) == d - 1
            d -= 1
        assert d == 1 and r > 0
        solved += 1
    assert solved >= 6


def test_minigrid_reasoning_styles_say_the_same_facts_in_their_own_order_and_words() -> None:
    weights = {**CorpusConfig().task_weights, "generate": 0.6}
    sources = {s: w for s, w in DEFAULT_SOURCE_WEIGHTS.items() if not s.startswith("frozen")}

    def thoughts(style: str) -> list[tuple[str, list[str]]]:
        config = CorpusConfig(task_weights=weights, source_weights=sources,
                              minigrid_reasoning=style)
        out = []
        for s in generate_corpus(300, seed=4, config=config):
            if s.task == "generate":
                m = re.fullmatch(r"<think>(.*)</think><answer>(.*)</answer>", s.answer)
                out.append((s.description, re.findall(r"[^.]+\.", m.group(1))))
        return out

    base, ahead_first, quoted = (thoughts(s) for s in ("target_first", "ahead_first", "quoted"))
    assert len(base) > 50 and [d for d, _ in base] == [d for d, _ in quoted]
    swapped = quotes = 0
    for (desc, said), (_, first), (_, quote) in zip(base, ahead_first, quoted, strict=True):
        said, first, quote = ([x.strip() for x in t] for t in (said, first, quote))
        # ahead_first: the same sentences, the object ahead's comparison first.
        assert sorted(first) == sorted(said)
        if len(said) == 2:  # where the asked-for object is; the object ahead, not it
            assert first == [said[1], said[0]]
            swapped += 1
        # quoted: the asked-for object's sentence is its description line, word for word.
        m = re.fullmatch(r"The (.+?) is (.+)\.", said[0])
        if m is None:
            assert quote == said
            continue
        line = re.fullmatch(r"I see (.+)\.", quote[0]).group(1)
        assert f"- {line}" in desc.splitlines() and line.endswith(f"{m.group(1)} {m.group(2)}")
        assert quote[1:] == said[1:]
        quotes += 1
    assert swapped > 5 and quotes > 20
    with pytest.raises(VlmAgentError, match="minigrid_reasoning"):
        generate_corpus(1, seed=0, config=CorpusConfig(minigrid_reasoning="backwards"))
