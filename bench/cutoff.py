"""Does ``--prior-cutoff`` change the policy PPO starts from? The untrained agent with the
policy head (which starts at zero) and each cutoff, against the zero-shot policy (plain
Eq. 1), on the same evaluation episodes.

At the start the head adds nothing, so a cutoff changes the policy only where it takes an
action as *unknown* (more than the cutoff below the state's best) and lifts it to the
state's average known action. On an env whose actions the model knows, a good cutoff
leaves the start equal to zero-shot; one that is too low lifts actions the model rightly
rules out (``bench/priors.py`` has the gaps).

    python bench/cutoff.py --env fetch                 # cutoffs 12 and 24, 100 episodes
    python bench/cutoff.py --env gotoredballgrey --cutoff 8 --cutoff 24

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="fetch")
    parser.add_argument("--cutoff", type=float, action="append",
                        help="a cutoff in nats (repeatable; default 12 and 24)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from vlmagent.agents import make_agent
    from vlmagent.evaluate import evaluate
    from vlmagent.stats import paired_diff

    def play(**opts: object) -> list[float]:
        agent = make_agent("vlm", env=args.env, **opts)
        with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
            return list(evaluate(agent, args.env, episodes=args.episodes,
                                 seed=args.seed).returns)

    zero = play()
    rows = []
    for cut in args.cutoff or [12.0, 24.0]:
        returns = play(policy_head=True, prior_cutoff=cut)
        d = paired_diff(returns, zero)
        rows.append({"cutoff": cut, "mean_return": d.mean_a, "minus_zeroshot": d.to_dict()})
        print(f"{args.env}: cutoff {cut:g}: {d.mean_a:.3f} against zero-shot {d.mean_b:.3f}, "
              f"{d.mean_diff:+.3f} (t {d.t:.2f}, n {d.n})", flush=True)
    print(json.dumps({"env": args.env, "episodes": args.episodes, "zeroshot": sum(zero) / len(zero),
                      "rows": rows, "machine": f"{platform.machine()} {os.cpu_count()} cores"}))


if __name__ == "__main__":
    main()
