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
- ``true`` (FrozenLake): the same after the reasoning the corpus would write for the state
  (where the goal is, the traps next to the agent), so a gap between ``own`` and ``true`` is
  the reasoning's, a gap between ``true`` and ``score`` the answer's;
- ``sampled``: the share of states where the written answer itself was valid and optimal;
- ``*_trap`` (FrozenLake, the states next to a trap): the same probabilities of a move into
  a trap, the one mistake that ends an episode.

    python bench/reasoning.py --env frozenlake --episodes 20 --set model=DIR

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


def states_of(agent, env_name: str, episodes: int, seed: int
              ) -> list[tuple[dict, list[int], list[int]]]:
    """(observation, optimal actions, moves into a trap) of every step of the scoring
    policy's episodes (the trap moves: FrozenLake's; none elsewhere)."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.evaluate import eval_seeds
    from vlmagent.pretrain.oracle import best_actions, frozenlake_trap_moves

    env = make_env(env_name)
    out = []
    for s in eval_seeds(seed, episodes):
        rng = torch.Generator().manual_seed(s)
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            obs, _ = env.reset(seed=s)
        done = False
        while not done:
            best, u = best_actions(env), env.unwrapped
            traps = (frozenlake_trap_moves(u.desc, *divmod(int(u.s), u.desc.shape[1]))
                     if hasattr(u, "desc") else [])
            if best:
                out.append(({"image": np.asarray(obs["image"]), "text": str(obs["text"])}, best,
                            traps))
            probs = agent.action_probs({"image": obs["image"][None], "text": [obs["text"]]})
            action = int(torch.multinomial(probs[0], 1, generator=rng))
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    env.close()
    return out


def true_reasoning(env_name: str, description: str) -> str | None:
    """What the corpus's ``generate`` sample would think (FrozenLake only)."""
    if env_name != "frozenlake":
        return None
    from vlmagent.pretrain.frozenlake_scenes import reasoning

    return reasoning(description)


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

    rows = []
    for env in args.env or ("frozenlake", "fetch", "gotoredballgrey"):
        score = make_agent("vlm", env=env, **{**opts, "policy": "score"})
        gen = make_agent("vlm", env=env, **{**opts, "policy": "generate"})
        tok, names = gen.scorer.tokenizer, list(gen.action_names)
        p = {k: [] for k in ("score", "own", "true", "sampled",
                             "score_trap", "own_trap", "true_trap", "sampled_trap")}
        with torch.no_grad():
            for obs, best, traps in states_of(score, env, args.episodes, args.seed):
                batch = {"image": obs["image"][None], "text": [obs["text"]]}
                probs = score.action_probs(batch)[0]
                p["score"].append(float(probs[best].sum()))
                (sample,), _ = gen.generate(batch, [torch.Generator().manual_seed(
                    len(p["score"]))])
                p["sampled"].append(float(sample.parsed.valid and sample.action in best))
                if traps:  # the states where one move ends the episode
                    p["score_trap"].append(float(probs[traps].sum()))
                    p["sampled_trap"].append(float(sample.action in traps))
                written = tok.decode(list(sample.tokens))
                if THINK_CLOSE in written:  # else it wrote no reasoning to answer after
                    q = answer_probs(gen, obs, written.split(THINK_CLOSE)[0], names)
                    p["own"].append(float(q[best].sum()))
                    if traps:
                        p["own_trap"].append(float(q[traps].sum()))
                truth = true_reasoning(env, obs["text"])
                if truth is not None:
                    lead = written.split(THINK_OPEN)[0] if THINK_OPEN in written else " "
                    q = answer_probs(gen, obs, f"{lead}{THINK_OPEN}{truth}", names)
                    p["true"].append(float(q[best].sum()))
                    if traps:
                        p["true_trap"].append(float(q[traps].sum()))
        row = {"env": env, "states": len(p["score"]), "trap_states": len(p["score_trap"]),
               **{k: (round(float(np.mean(v)), 3) if v else None) for k, v in p.items()}}
        rows.append(row)
        print(f"{env}: {row['states']} states; P(optimal) scoring {row['score']}, answer after "
              f"its own reasoning {row['own']}, after the corpus's reasoning {row['true']}; "
              f"written answer valid and optimal {row['sampled']}", flush=True)
        if p["score_trap"]:
            print(f"{env}: {row['trap_states']} states next to a trap; P(a move into it) scoring "
                  f"{row['score_trap']}, answer after its own reasoning {row['own_trap']}, after "
                  f"the corpus's {row['true_trap']}; written {row['sampled_trap']}", flush=True)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "threads": torch.get_num_threads(), "settings": args.set, "envs": rows}))


if __name__ == "__main__":
    main()
