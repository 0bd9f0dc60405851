"""Does the bundled model write valid answers? The generating policy zero-shot against the
scoring one, on the same evaluation episodes.

For each env, the untrained VLM plays ``--episodes`` evaluation episodes twice, as the
scoring policy (Eq. 1) and as the generating policy (``--policy generate``: it writes
``<think>...</think><answer>ACTION</answer>``, sampled), on the same env seeds (each
episode samples from its own generator, so the two share their env seeds, not their
random numbers: the policies draw differently). Printed per env: the share of invalid
steps (no single valid answer: the env took the fallback action), both mean returns and
the paired difference generate - score with its t.

    python bench/answers.py                       # the three envs, 100 episodes each
    python bench/answers.py --env fetch --episodes 200 --set model=DIR
    python bench/answers.py --pair A.log B.log    # two models' runs, A - B per episode

The last line is one JSON object (with each episode's returns, to pair two models' runs).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import sys
import time

ENVS = ("frozenlake", "fetch", "gotoredballgrey")


def policy_args(parser: argparse.ArgumentParser, episodes: int) -> None:
    """The options of a bench that plays both policies (also bench/reasoning.py's)."""
    parser.add_argument("--env", action="append", help="env (repeatable; default: all three)")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a VLMConfig field for both policies (e.g. model=DIR)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")


def vlm_options(args: argparse.Namespace) -> dict:
    """The hub offline, torch's threads set, and the ``--set`` fields (a bad one: one line)."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent.agents.config import VLMConfig
    from vlmagent.errors import VlmAgentError
    from vlmagent.settings import assignments

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        (opts,) = assignments(args.set, VLMConfig)
    except VlmAgentError as err:
        sys.exit(str(err))
    return opts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    policy_args(parser, episodes=100)
    parser.add_argument("--max-new-tokens", type=int, default=64)
    parser.add_argument("--pair", nargs=2, metavar=("A", "B"),
                        help="compare two earlier runs' outputs (same envs, episodes, seed)")
    args = parser.parse_args()
    if args.pair:
        pair(*args.pair)
        return
    opts = vlm_options(args)
    import torch

    from vlmagent.agents import make_agent
    from vlmagent.evaluate import evaluate
    from vlmagent.stats import paired_diff

    rows = []
    for env in args.env or ENVS:
        stats, seconds = {}, {}
        for policy in ("score", "generate"):
            agent = make_agent("vlm", env=env, **{**opts, "policy": policy,
                                                  "max_new_tokens": args.max_new_tokens})
            t0 = time.perf_counter()
            with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
                stats[policy] = evaluate(agent, env, episodes=args.episodes, seed=args.seed)
            seconds[policy] = time.perf_counter() - t0
        gen, score = stats["generate"], stats["score"]
        d = paired_diff(gen.returns, score.returns)
        row = {"env": env, "episodes": args.episodes, "invalid_share": gen.invalid_share,
               "score_return": score.mean_return, "generate_return": gen.mean_return,
               "diff": d.mean_diff, "t": d.t, "ci95": list(d.ci95),
               "score_steps_per_s": round(sum(score.lengths) / seconds["score"], 1),
               "generate_steps_per_s": round(sum(gen.lengths) / seconds["generate"], 1),
               "score_returns": list(score.returns), "generate_returns": list(gen.returns)}
        rows.append(row)
        print(f"{env}: invalid steps {gen.invalid_share:.1%}; return score {score.mean_return:.3f}"
              f", generate {gen.mean_return:.3f} ({d.mean_diff:+.3f}, t {d.t:.2f}, 95% CI "
              f"[{d.ci95[0]:+.3f}, {d.ci95[1]:+.3f}], n {d.n}); env steps/s score "
              f"{row['score_steps_per_s']}, generate {row['generate_steps_per_s']}", flush=True)
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "threads": torch.get_num_threads(), "settings": args.set, "envs": rows}))


def pair(a_log: str, b_log: str) -> None:
    """Model A minus model B, per env and policy, paired on the episodes both played."""
    from vlmagent.stats import paired_diff

    runs = []
    for path in (a_log, b_log):
        with open(path) as f:
            last = json.loads(f.read().strip().splitlines()[-1])
        runs.append({r["env"]: r for r in last["envs"]})
    a, b = runs
    for env in [e for e in a if e in b]:
        if "score_returns" not in a[env] or "score_returns" not in b[env]:
            sys.exit(f"{env}: an output without per-episode returns (rerun it)")
        for policy in ("score", "generate"):
            d = paired_diff(a[env][f"{policy}_returns"], b[env][f"{policy}_returns"])
            print(f"{env} {policy}: A {a[env][f'{policy}_return']:.3f}, B "
                  f"{b[env][f'{policy}_return']:.3f}, A - B {d.mean_diff:+.3f} (t {d.t:.2f}, "
                  f"95% CI [{d.ci95[0]:+.3f}, {d.ci95[1]:+.3f}], n {d.n})")


if __name__ == "__main__":
    main()
