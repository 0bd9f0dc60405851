"""Does the policy read its mission? Two probes of the binding a MiniGrid mission needs:
which of the things the agent sees is the one its mission names.

- ``mission swap`` (the benchmark envs, the policy as the agent runs it): on the states
  of the zero-shot policy's evaluation episodes (``bench/anatomy.py``'s, the same seeds
  as ``vlmagent zeroshot``), the mission's object is replaced by another object the agent
  sees (``go fetch a blue ball`` -> ``go fetch a red key`` when a red key is listed), the
  image left as it is. Reported: the mean total-variation distance between the two
  action distributions (0: the policy never reads which object its mission names),
  beside the same distance for the oracle (uniform over its optimal actions for either
  object: how far a policy that follows its mission moves), and, on Fetch states facing
  an object, P(pick up) when the object ahead is the one asked for against when it is
  not.
- ``corpus pickup`` (the same policy on held-out corpus pickup scenes, seed
  ``--corpus-seed``): P(pick up) by what is 1 step ahead: the asked-for object, one that
  shares only its color or its type, neither, a wall, something else (a door), nothing.
- ``lookup`` (``--model DIR``'s language model, on held-out corpus scenes, seed
  ``--corpus-seed``, never a benchmark): "Where is the red key?" after the description;
  every place the description lists is a candidate answer (``The red key is 3 steps to
  my left.``), scored by the pretraining scorer (summed over the answer's tokens).
  Reported: how often the right place scores best, against chance (one over the
  candidates). This is the lookup the action question needs, asked at the end of the
  prompt instead of at its start.

    python bench/binding.py --env fetch --env gotoredballgrey --episodes 100
    python bench/binding.py --model /tmp/old/vlmagent/assets/vlmagent-tiny
    python bench/binding.py --model DIR --episodes 0 --pickups 0   # the lookups only

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
from typing import Any

import numpy as np

ENVS = ("fetch", "gotoredballgrey")
_MISSION = re.compile(r"^(My mission is: .*?)(\w+) (key|ball|box)(\.?)$", re.M)


def swapped_missions(text: str) -> list[tuple[str, str]]:
    """(object, the description ``text`` with its mission's object replaced by it), once
    per other (color, type) the agent sees (``red key``); none when the mission names no
    object."""
    from vlmagent.pretrain.scene_text import seen_things

    m = _MISSION.search(text)
    if m is None:
        return []
    asked = f"{m.group(2)} {m.group(3)}"
    others = []
    for thing, _ in seen_things(text):
        words = thing.split()
        if len(words) == 3 and words[2] in ("key", "ball", "box"):
            obj = f"{words[1]} {words[2]}"
            if obj != asked and obj not in others:
                others.append(obj)
    return [(obj, text[:m.start(2)] + obj + m.group(4) + text[m.end():]) for obj in others]


def _labels(env: Any) -> dict[str, Any]:
    """anatomy's labels, and the oracle's optimal actions were the mission's object any
    other (color, type) of the grid (``best_for``)."""
    from anatomy import _labels as anatomy_labels

    from vlmagent.pretrain import oracle

    out = anatomy_labels(env)
    u = env.unwrapped
    task, _ = oracle.env_task(u)
    cells: dict[str, list[tuple[int, int]]] = {}
    for x in range(u.grid.width):
        for y in range(u.grid.height):
            obj = u.grid.get(x, y)
            if obj is not None and obj.type in ("key", "ball", "box"):
                cells.setdefault(f"{obj.color} {obj.type}", []).append((x, y))
    out["best_for"] = {
        obj: list(oracle.minigrid_best_actions(u.grid, u.agent_pos, u.agent_dir, where, task))
        for obj, where in cells.items()}
    return out


def _uniform(best: list[int], n: int) -> np.ndarray:
    p = np.zeros(n)
    if best:
        p[best] = 1.0 / len(best)
    return p


def mission_swap(agent: Any, env_name: str, episodes: int, seed: int) -> dict[str, Any]:
    """The mission-swap probe on ``env_name``'s evaluation states (see the module doc)."""
    import torch
    from anatomy import play  # bench/ is on sys.path when this file runs as a script

    played = play(agent, env_name, episodes, seed, label=_labels)
    steps = [st for ep in played for st in ep.steps]
    n = agent.num_actions
    pairs = []  # (step index, swapped text)
    oracle_tv = []
    for i, st in enumerate(steps):
        for obj, text in swapped_missions(st.obs["text"]):
            pairs.append((i, text))
            best_for = st.label["best_for"]
            oracle_tv.append(0.5 * float(np.abs(
                _uniform(st.label["best"], n) - _uniform(best_for.get(obj, []), n)).sum()))
    tv = []
    for k in range(0, len(pairs), 32):
        chunk = pairs[k:k + 32]
        obs = {"image": np.stack([steps[i].obs["image"] for i, _ in chunk]),
               "text": [t for _, t in chunk]}
        with torch.no_grad():
            p = agent.action_probs(obs).double().cpu().numpy()
        for row, (i, _) in enumerate(chunk):
            tv.append(0.5 * float(np.abs(p[row] - steps[i].info).sum()))
    out: dict[str, Any] = {"env": env_name, "episodes": episodes, "states": len(steps),
                           "swapped_states": len({i for i, _ in pairs}),
                           "swaps": len(pairs),
                           "mean_tv": float(np.mean(tv)) if tv else None,
                           "max_tv": float(np.max(tv)) if tv else None,
                           "oracle_mean_tv": float(np.mean(oracle_tv)) if oracle_tv else None}
    names = list(agent.action_names)
    if "pick up" in names:
        pick = names.index("pick up")
        target, wrong = [], []
        for st in steps:
            if st.label["fatal"]:
                wrong.append(st.info[pick])
            elif pick in st.label["best"] and _facing_object(st.obs["text"]):
                target.append(st.info[pick])
        out["p_pickup_facing_target"] = float(np.mean(target)) if target else None
        out["p_pickup_facing_wrong"] = float(np.mean(wrong)) if wrong else None
        out["facing_target_states"], out["facing_wrong_states"] = len(target), len(wrong)
    return out


def _ahead(text: str) -> str | None:
    """What the description lists 1 step ahead (``a red key``, ``a grey wall``), if any."""
    from vlmagent.pretrain.scene_text import seen_things

    return next((t for t, w in seen_things(text) if w == "1 step ahead of me"), None)


def _facing_object(text: str) -> bool:
    thing = _ahead(text)
    return thing is not None and thing.split()[-1] in ("key", "ball", "box")


def lookup(model: str, samples: int, corpus_seed: int, sources: list[str] | None = None
           ) -> dict[str, Any]:
    """The lookup probe (see the module doc) on ``samples`` held-out corpus scenes (of
    ``sources``, default: the corpus's MiniGrid sources)."""
    import torch

    from vlmagent.models.families import get_family
    from vlmagent.models.loading import resolve_model_path
    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus
    from vlmagent.pretrain.scene_text import cap, seen_things
    from vlmagent.pretrain.train import load_processor_and_model
    from vlmagent.prompts import PromptBuilder
    from vlmagent.scoring import ActionScorer

    processor, lm = load_processor_and_model(resolve_model_path(model))
    lm.eval()
    family = get_family("idefics")  # the pretraining scorer's, summed: the answers share
    scorer = ActionScorer(lm, processor, family,  # "The red key is", not their length
                          PromptBuilder(processor, family, state_template="{}",
                                        action_template="{}"),
                          mode="prefix", action_norm="sum")
    size = int(lm.config.vision_config.image_size)
    cfg = CorpusConfig(task_weights={"spatial": 1.0}, text_prob=1.0)  # MiniGrid scenes:
    cfg.source_weights = ({k: 1.0 for k in sources} if sources else
                          {k: v for k, v in cfg.source_weights.items()
                           if not k.startswith("frozenlake")})
    hits, chance, n = [], [], 0
    for s in iter_corpus(samples * 4, corpus_seed, image_size=size, config=cfg):
        q = re.search(r"\nWhere is (the .+)\?$", s.prompt)
        if q is None or s.answer.startswith("I don't see"):
            continue
        places = list(dict.fromkeys(w for _, w in seen_things(s.description)))
        if len(places) < 2:
            continue
        answers = [f"{cap(q.group(1))} is {w}." for w in places]
        with torch.no_grad():
            enc = scorer.encode(s.image[None], [s.prompt], answers)
            ll = scorer.score_encoded(enc).log_likelihoods[0].float().numpy()
        hits.append(answers[int(np.argmax(ll))] == s.answer)
        chance.append(1.0 / len(answers))
        n += 1
        if n == samples:
            break
    return {"model": str(model), "sources": sorted(cfg.source_weights), "questions": n,
            "accuracy": float(np.mean(hits)), "chance": float(np.mean(chance))}


def corpus_pickup(agent: Any, samples: int, corpus_seed: int) -> dict[str, Any]:
    """On held-out corpus pickup scenes (``BabyAI-PickupDist``/``PickupLoc``, the agent
    often put in front of an object): the policy's P(pick up) by what is 1 step ahead (the
    asked-for object; one sharing its color or type; neither; a wall; nothing)."""
    import torch

    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus

    cfg = CorpusConfig(source_weights={"BabyAI-PickupDist-v0": 1.0, "BabyAI-PickupLoc-v0": 1.0},
                       task_weights={"action": 1.0}, facing_prob=0.6, facing_target_prob=0.2)
    rows = []
    for s in iter_corpus(samples, corpus_seed, image_size=224, config=cfg):
        thing = _ahead(s.description)
        if thing is None or not _facing_object(s.description):
            rows.append((s, "nothing" if thing is None else "a wall"
                         if thing.endswith(" wall") else "something else"))
            continue
        color, kind_word = thing.split()[-2:]
        mission = _MISSION.search(s.description)
        said = set(re.findall(r"\w+", mission.group(0))) if mission else set()
        kind = ("the asked-for object" if "pick up" in s.best_actions
                else "its color" if color in said
                else "its type" if kind_word in said else "neither")
        rows.append((s, kind))
    pick = list(agent.action_names).index("pick up")
    p = []
    for k in range(0, len(rows), 32):
        chunk = [s for s, _ in rows[k:k + 32]]
        with torch.no_grad():
            p += agent.action_probs({"image": np.stack([s.image for s in chunk]),
                                     "text": [s.description for s in chunk]})[:, pick].tolist()
    out: dict[str, Any] = {}
    for kind in ("the asked-for object", "its color", "its type", "neither", "a wall",
                 "something else", "nothing"):
        got = [q for q, (_, k) in zip(p, rows, strict=True) if k == kind]
        out[kind] = {"states": len(got), "p_pickup": float(np.mean(got)) if got else None}
    return out


def _num(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", action="append", choices=ENVS)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed")
    ap.add_argument("--model", default="tiny")
    ap.add_argument("--lookups", type=int, default=300, help="lookup questions (0: skip)")
    ap.add_argument("--pickups", type=int, default=600,
                    help="held-out corpus pickup scenes (0: skip)")
    ap.add_argument("--corpus-seed", type=int, default=424242)
    ap.add_argument("--lookup-source", action="append", default=None, metavar="ID",
                    help="lookups on these corpus sources only (repeatable; default: the "
                         "corpus's MiniGrid sources)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent.agents import make_agent

    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    for env_name in args.env or list(ENVS):
        agent = make_agent("vlm", env=env_name, model=args.model)
        row = mission_swap(agent, env_name, args.episodes, args.seed)
        line = (f"{env_name}: mission swap on {row['swapped_states']} of {row['states']} "
                f"states, mean TV {_num(row['mean_tv'])} (max {_num(row['max_tv'])}; the "
                f"oracle's {_num(row['oracle_mean_tv'])})")
        if row.get("facing_target_states") or row.get("facing_wrong_states"):
            line += (f"; P(pick up) facing the asked-for object "
                     f"{_num(row['p_pickup_facing_target'])} ({row['facing_target_states']}), "
                     f"a wrong one {_num(row['p_pickup_facing_wrong'])} "
                     f"({row['facing_wrong_states']})")
        print(line, flush=True)
        rows.append(row)
    ahead = None
    if args.pickups:
        agent = make_agent("vlm", env="fetch", model=args.model)
        ahead = corpus_pickup(agent, args.pickups, args.corpus_seed)
        print("held-out corpus pickup scenes, P(pick up) by what is ahead: " + ", ".join(
            f"{k} {_num(v['p_pickup'])} ({v['states']})" for k, v in ahead.items()
            if v["states"]))
    found = None
    if args.lookups:
        found = lookup(args.model, args.lookups, args.corpus_seed, args.lookup_source)
        print(f"lookup on held-out corpus scenes: {found['accuracy']:.3f} right "
              f"(chance {found['chance']:.3f}, {found['questions']} questions)")
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "threads": torch.get_num_threads(), "envs": rows, "corpus_pickup": ahead,
                      "lookup": found}))


if __name__ == "__main__":
    main()
