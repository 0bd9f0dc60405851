"""Where does the generating policy lose to the scoring one: in its reasoning, or in the answer
it writes after it?

On the states of the scoring policy's own zero-shot episodes (``--episodes`` evaluation
episodes per env, its actions sampled), for each state:

- ``score``: the scoring policy's probability of an optimal action (the oracle's,
  :func:`vlmagent.pretrain.oracle.best_actions`);
- ``own``: the generating policy writes its reasoning (sampled as in ``--policy generate``);
  then each of the env's answers ``<answer>ACTION</answer>`` is teacher-forced after that
  reasoning, and the probability of an optimal one among them is read (the answer's
  distribution given the reasoning, restricted to valid answers);
- ``true``: the same after the reasoning the corpus would write for the state, with the
  corpus settings of the model's ``pretrain.json`` (FrozenLake: where the goal is, the traps
  next to the agent; MiniGrid: where the nearest asked-for object is, and that an object
  ahead is not it), so a gap between ``own`` and ``true`` is
  the reasoning's, a gap between ``true`` and ``score`` the answer's;
- ``sampled``: the share of states where the written answer itself was valid and optimal;
- ``said``: the share of states where the written reasoning is the corpus's, word for word;
- ``*_fatal`` (the states where one action ends the episode without reward: FrozenLake next
  to a trap, Fetch facing an object the mission does not ask for): the same probabilities of
  that action.

    python bench/reasoning.py --env frozenlake --episodes 20 --set model=DIR

(Before 2026-12-25 the ``*_fatal`` keys were ``*_trap``, FrozenLake's only.)

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform

import numpy as np


def states_of(agent, env_name: str, episodes: int, seed: int, corpus: dict
              ) -> list[tuple[dict, list[int], list[int], str]]:
    """(observation, optimal actions, fatal actions, the corpus's reasoning) of every step of
    the scoring policy's episodes. Fatal: the one move that ends the episode without reward
    (FrozenLake: into an adjacent trap; Fetch: ``pick up`` facing an object the mission does
    not ask for), as :func:`anatomy._labels` finds them."""
    import torch
    from anatomy import _labels

    from vlmagent.envs import make_env
    from vlmagent.evaluate import eval_seeds

    env = make_env(env_name)
    out = []
    for s in eval_seeds(seed, episodes):
        rng = torch.Generator().manual_seed(s)
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            obs, _ = env.reset(seed=s)
        done = False
        while not done:
            lab = _labels(env)
            if lab["best"]:
                text = str(obs["text"])
                out.append(({"image": np.asarray(obs["image"]), "text": text}, lab["best"],
                            lab["fatal"], true_reasoning(env, text, corpus)))
            probs = agent.action_probs({"image": obs["image"][None], "text": [obs["text"]]})
            action = int(torch.multinomial(probs[0], 1, generator=rng))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()
    return out


def corpus_of(model: str | None) -> dict:
    """The corpus settings a model was pretrained with last (its ``pretrain.json``'s last
    stage; a model without one: none, so the defaults)."""
    from vlmagent.models.loading import resolve_model_path
    from vlmagent.pretrain.recipe import trained_corpus

    record = os.path.join(resolve_model_path(model), "pretrain.json")
    if not os.path.isfile(record):
        return {}
    with open(record) as f:
        return trained_corpus(json.load(f))


def true_reasoning(env, description: str, corpus: dict) -> str:
    """What the corpus's ``generate`` sample would think in this state, with the model's
    ``corpus`` settings: FrozenLake's or MiniGrid's reasoning, the corpus's own functions."""
    u = env.unwrapped
    if hasattr(u, "desc"):
        from vlmagent.pretrain import frozenlake_scenes

        return frozenlake_scenes.reasoning(description, corpus.get("trap_conclusions", False))
    from vlmagent.pretrain import minigrid_scenes
    from vlmagent.pretrain.oracle import env_task, front_pos

    _, targets = env_task(u)
    ahead = front_pos(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir))
    return minigrid_scenes.reasoning(description, minigrid_scenes.mission_target(u),
                                     ahead in set(map(tuple, targets)),
                                     corpus.get("minigrid_reasoning", "target_first"))


def answer_probs(gen, obs: dict, thought: str, names) -> np.ndarray:
    """P(each valid answer | the prompt, ``<think>thought</think>``), teacher-forced and
    renormalised over the answers. Each continuation is tokenized whole, as the corpus's
    answers were (``</think><answer>`` is one token of the bundled tokenizer)."""
    import torch

    from vlmagent.answers import ANSWER_CLOSE, ANSWER_OPEN, THINK_CLOSE

    tok, samples = gen.scorer.tokenizer, []
    for name in names:
        ids = tok(f"{thought}{THINK_CLOSE}{ANSWER_OPEN}{name}{ANSWER_CLOSE}",
                  add_special_tokens=False).input_ids
        samples.append(gen._read(tuple(ids), torch.zeros(len(ids))))
    batch = {"image": np.stack([obs["image"]] * len(names)), "text": [obs["text"]] * len(names)}
    lp, _, _ = gen.sequence_logprobs(batch, samples)
    # The thought is the same in every row; what differs is the answer's own tokens.
    lp = lp.double() - lp.double().max()
    return (lp.exp() / lp.exp().sum()).numpy()


def main() -> None:
    from answers import policy_args, vlm_options

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    policy_args(parser, episodes=20)
    args = parser.parse_args()
    opts = vlm_options(args)
    import torch

    from vlmagent.agents import make_agent
    from vlmagent.answers import THINK_CLOSE, THINK_OPEN

    rows, corpus = [], corpus_of(opts.get("model"))
    for env in args.env or ("frozenlake", "fetch", "gotoredballgrey"):
        score = make_agent("vlm", env=env, **{**opts, "policy": "score"})
        gen = make_agent("vlm", env=env, **{**opts, "policy": "generate"})
        tok, names = gen.scorer.tokenizer, list(gen.action_names)
        p = {k: [] for k in ("score", "own", "true", "sampled", "said", "score_fatal",
                             "own_fatal", "true_fatal", "sampled_fatal", "said_fatal")}
        with torch.no_grad():
            for obs, best, fatal, truth in states_of(score, env, args.episodes, args.seed,
                                                     corpus):
                batch = {"image": obs["image"][None], "text": [obs["text"]]}
                probs = score.action_probs(batch)[0]
                p["score"].append(float(probs[best].sum()))
                (sample,), _ = gen.generate(batch, [torch.Generator().manual_seed(
                    len(p["score"]))])
                p["sampled"].append(float(sample.parsed.valid and sample.action in best))
                if fatal:  # the states where one action ends the episode
                    p["score_fatal"].append(float(probs[fatal].sum()))
                    p["sampled_fatal"].append(float(sample.action in fatal))
                written = tok.decode(list(sample.tokens))
                if THINK_CLOSE in written:  # else it wrote no reasoning to answer after
                    thought = written.split(THINK_CLOSE)[0]
                    said = float(thought.split(THINK_OPEN)[-1].strip() == truth.strip())
                    p["said"].append(said)
                    q = answer_probs(gen, obs, thought, names)
                    p["own"].append(float(q[best].sum()))
                    if fatal:
                        p["own_fatal"].append(float(q[fatal].sum()))
                        p["said_fatal"].append(said)
                lead = written.split(THINK_OPEN)[0] if THINK_OPEN in written else " "
                q = answer_probs(gen, obs, f"{lead}{THINK_OPEN}{truth}", names)
                p["true"].append(float(q[best].sum()))
                if fatal:
                    p["true_fatal"].append(float(q[fatal].sum()))
        row = {"env": env, "states": len(p["score"]), "fatal_states": len(p["score_fatal"]),
               **{k: (round(float(np.mean(v)), 3) if v else None) for k, v in p.items()}}
        rows.append(row)
        print(f"{env}: {row['states']} states; P(optimal) scoring {row['score']}, answer after "
              f"its own reasoning {row['own']}, after the corpus's reasoning {row['true']}; "
              f"written answer valid and optimal {row['sampled']}; reasoning the corpus's "
              f"{row['said']}", flush=True)
        if p["score_fatal"]:
            where = "next to a trap" if env == "frozenlake" else "facing a wrong object"
            print(f"{env}: {row['fatal_states']} states {where}; P(the fatal action) scoring "
                  f"{row['score_fatal']}, answer after its own reasoning {row['own_fatal']}, after "
                  f"the corpus's {row['true_fatal']}; written {row['sampled_fatal']}; "
                  f"reasoning the corpus's {row['said_fatal']}", flush=True)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "threads": torch.get_num_threads(), "settings": args.set, "envs": rows}))


if __name__ == "__main__":
    main()
