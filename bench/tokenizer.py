"""The bundled model against an earlier one: tokens per state, and zero-shot (and random) on
the same evaluation episodes, per env, with paired t.

The other model is the bundled ``vlmagent-tiny`` of a git revision of this checkout (issue
20 retrained it with a phrase-level tokenizer), or any model directory (``--model-dir``).
Both run through THIS version's code, so only the model (weights and tokenizer) differs.

- tokens per state: the state prompt's tokens (image placeholder, template and
  description, up to the value token) and the packed row the scorer runs (prefix + every
  action's continuation), mean over ``--states`` states of random-action episodes;
- zero-shot: sampling, on vlmagent's fixed evaluation seeds, ``--episodes`` per env;
  paired differences new - old and new - random (same env seeds and sampler seeds).

Run: ``python bench/tokenizer.py --against REV [--episodes 200] [--env fetch ...]``;
the last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
ENVS = ("frozenlake", "fetch", "gotoredballgrey")
ASSET = "vlmagent/assets/vlmagent-tiny"


def model_at(rev: str, into: Path) -> Path:
    """The bundled model directory of revision ``rev``, unpacked under ``into``."""
    archive = into / "model.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", "-o", str(archive),
                    rev, ASSET], check=True)
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into / ASSET


def tokens_per_state(agent, env_name: str, states: int) -> dict[str, float]:
    from vlmagent.envs import make_env
    from vlmagent.scoring import shared_prefix_length

    env = make_env(env_name)
    rng = np.random.default_rng(0)
    prompt, packed = [], []
    obs, _ = env.reset(seed=0)
    for i in range(states):
        enc = agent._encode(obs["image"][None], [obs["text"]])
        prompt.append(enc.value_pos[0] + 1)
        p = shared_prefix_length(enc, 0)
        packed.append(p + sum(len(s) - p for s in enc.seqs[0]))
        obs, _, term, trunc, _ = env.step(int(rng.integers(env.action_space.n)))
        if term or trunc:
            obs, _ = env.reset(seed=i + 1)
    env.close()
    return {"state_prompt_tokens": float(np.mean(prompt)),
            "packed_row_tokens": float(np.mean(packed))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--against", help="git revision whose bundled model to compare with")
    group.add_argument("--model-dir", type=Path, help="a model directory to compare with")
    ap.add_argument("--env", action="append", help="env (repeatable; default: all three)")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--states", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="evaluation seed")
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import contextlib
    import io

    from vlmagent.agents import make_agent
    from vlmagent.evaluate import evaluate
    from vlmagent.stats import paired_diff

    envs = args.env or list(ENVS)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        other = args.model_dir or model_at(args.against, Path(tmp))
        label = args.against or str(args.model_dir)
        for env_name in envs:
            row: dict = {"env": env_name, "episodes": args.episodes}
            returns = {}
            for name, model in (("new", "tiny"), ("old", str(other))):
                agent = make_agent("vlm", env=env_name, model=model)
                row[f"{name}_tokens"] = tokens_per_state(agent, env_name, args.states)
                with contextlib.redirect_stdout(io.StringIO()):  # BabyAI's "Sampling rejected"
                    stats = evaluate(agent, env_name, episodes=args.episodes, seed=args.seed)
                returns[name] = stats.returns
                del agent
            with contextlib.redirect_stdout(io.StringIO()):
                returns["random"] = evaluate(make_agent("random", env=env_name), env_name,
                                             episodes=args.episodes, seed=args.seed).returns
            for name in returns:
                row[f"{name}_mean_return"] = float(np.mean(returns[name]))
            row["new_vs_old"] = paired_diff(returns["new"], returns["old"]).to_dict()
            row["new_vs_random"] = paired_diff(returns["new"], returns["random"]).to_dict()
            row["old_vs_random"] = paired_diff(returns["old"], returns["random"]).to_dict()
            rows.append(row)
            print(json.dumps(row), flush=True)
    print()
    print(f"| env | tokens per state prompt, {label} -> now | packed row | zero-shot {label} "
          "| zero-shot now | random | now - before (t) | now - random (t) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        o, n = r["old_tokens"], r["new_tokens"]
        nv, nr = r["new_vs_old"], r["new_vs_random"]
        print(f"| {r['env']} | {o['state_prompt_tokens']:.0f} -> {n['state_prompt_tokens']:.0f} "
              f"| {o['packed_row_tokens']:.0f} -> {n['packed_row_tokens']:.0f} "
              f"| {r['old_mean_return']:.3f} | {r['new_mean_return']:.3f} "
              f"| {r['random_mean_return']:.3f} | {nv['mean_diff']:+.3f} ({nv['t']:.1f}) "
              f"| {nr['mean_diff']:+.3f} ({nr['t']:.1f}) |")
    print(json.dumps({"machine": f"{platform.machine()} {os.cpu_count()} cores",
                      "against": label, "rows": rows}))


if __name__ == "__main__":
    sys.exit(main())
