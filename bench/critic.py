"""How much of the return can the value head's input carry? A check of the critic's features.

Plays the zero-shot policy of the bundled model (or ``--model``) for ``--envs`` x
``--steps`` steps, computes each state's Monte Carlo discounted return (states of episodes
that finished inside the rollout only), and fits a ridge regression from each candidate
value input (``VLMConfig.value_input``: ``last``, ``mean``, ``last+mean``) to the return.
Fitted on the episodes of the first half of the envs, scored (R^2) on the other half, so
no episode is on both sides (each feature also by an MLP, ``_mlp``: is the return there
non-linearly). Beside them, a ridge fit of the description's word and word-pair counts
(``r2_text``), and of where the mission's object (or FrozenLake's goal) is
(``r2_target``): how much of the return the state's text carries at all. A feature that
explains little of the return variance cannot give the value head, and so the advantages,
much to work with. Also scored on the same held-out states: the predictions of the value
head a run starts with (``r2_head``: the head shipped with the model,
``value_head.safetensors``, when it has one; else a random head, whose R^2 says nothing),
as they are, no fit.

``--target distance`` fits the same features to a target without the policy's noise
instead: each state's distance to success, the steps of the oracle's shortest path in the
env's own actions (:func:`vlmagent.pretrain.oracle.distance`; states from which none
succeeds are left out), on the states the zero-shot policy visits in ``--episodes`` episodes
(held out: the second half of the episodes). A single Monte Carlo return is mostly the
sampling policy's luck (the parsed position of the mission's object explains 17% of it at
most), so its R^2 cannot say whether the features read the state; a critic that reads the
state can predict the distance (the value is a falling function of it). The head is then
scored by ``head_rank``, the correlation of its predictions with minus the distance (does
it rank nearer states higher?), and by ``r2_head_line``: the held-out R^2 of a straight line
from its prediction to the distance, fitted on the training states (its one number put on
the distance's scale; no other feature).

``--attention`` adds an attention-pooling head trained on every token's hidden state of the
state prompt (``r2_attention``: does the information sit in other tokens than the last?),
``--tune STEPS`` the value path trained end to end on the training states (``r2_tuned``:
LoRA on the top two layers and the value head, the input not detached; can the trunk learn
to carry it?), both early-stopped on training states and scored on the held-out ones.
``--tune STEPS --tune-corpus SAMPLES`` trains that value path on the pretraining corpus's
states and value targets instead (``r2_corpus_tuned``, ``corpus_tuned_head_corr``): what a
critic pretrained with the model would know of an env it never saw.

    python bench/critic.py --env fetch
    python bench/critic.py --env frozenlake --envs 8 --steps 128
    python bench/critic.py --env fetch --target distance --attention --tune 2000
    python bench/critic.py --env gotoredballgrey --target distance --episodes 128
    python bench/critic.py --env fetch --target distance --tune 3000 --tune-corpus 20000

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

VALUE_INPUTS = ("last", "mean", "last+mean")


def mc_returns(rewards: np.ndarray, done: np.ndarray, valid: np.ndarray, gamma: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """(T, N) discounted returns and the mask of states whose episode ended in the rollout."""
    t_len, n = rewards.shape
    ret = np.zeros((t_len, n))
    known = np.zeros((t_len, n), dtype=bool)
    for i in range(n):
        g, complete = 0.0, False
        for t in reversed(range(t_len)):
            if not valid[t, i]:
                g, complete = 0.0, False
                continue
            if done[t, i]:
                g, complete = 0.0, True
            g = rewards[t, i] + gamma * g
            ret[t, i], known[t, i] = g, complete
    return ret, known


def oracle_states(agent: object, env_name: str, episodes: int, seed: int
                  ) -> tuple[dict, np.ndarray, np.ndarray]:
    """The states the (sampling) agent visits in ``episodes`` episodes (env seeds from
    ``1000 + seed * 100``) from which the oracle succeeds, the oracle's distance from each,
    and which are fitted on (the first half of the episodes)."""
    import torch

    from vlmagent.envs import make_env
    from vlmagent.episodes import play_episodes, sampling
    from vlmagent.pretrain import oracle

    envs = [make_env(env_name) for _ in range(8)]
    decide = sampling(agent, torch.Generator().manual_seed(seed))
    played = play_episodes(envs, [1000 + seed * 100 + i for i in range(episodes)], decide,
                           label=oracle.distance)
    images, texts, y, held = [], [], [], []
    for ep in played:
        for st in ep.steps:
            if st.label > 0:
                images.append(st.obs["image"])
                texts.append(st.obs["text"])
                y.append(float(st.label))
                held.append(ep.index >= episodes // 2)
    return ({"image": np.stack(images), "text": texts}, np.asarray(y),
            ~np.asarray(held))


def ridge_r2(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, y_te: np.ndarray) -> float:
    """Held-out R^2 of the best ridge penalty (chosen on a split of the training part)."""
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a, b = (x_tr - mu) / sd, (x_te - mu) / sd

    def fit(x: np.ndarray, y: np.ndarray, lam: float) -> tuple[np.ndarray, float]:
        ym = y.mean()
        w = np.linalg.solve(x.T @ x + lam * np.eye(x.shape[1]), x.T @ (y - ym))
        return w, ym

    def r2(x: np.ndarray, y: np.ndarray, w: np.ndarray, ym: float) -> float:
        return 1.0 - float(((x @ w + ym - y) ** 2).mean() / max(y.var(), 1e-12))

    cut = len(a) * 3 // 4
    lams = [10.0 ** k for k in range(-2, 5)]
    best = max(lams, key=lambda lam: r2(a[cut:], y_tr[cut:], *fit(a[:cut], y_tr[:cut], lam)))
    return r2(b, y_te, *fit(a, y_tr, best))


def text_features(texts: list[str], fit_on: np.ndarray) -> np.ndarray:
    """Counts of each word and word pair of the descriptions (the vocabulary of the
    ``fit_on`` ones): what a critic that reads the text could know, linearly."""
    def grams(text: str) -> list[str]:
        words = text.lower().replace(".", " ").replace(",", " ").split()
        return words + [f"{a} {b}" for a, b in zip(words, words[1:], strict=False)]

    vocab: dict[str, int] = {}
    for i in np.nonzero(fit_on)[0]:
        for g in grams(texts[i]):
            vocab.setdefault(g, len(vocab))
    x = np.zeros((len(texts), len(vocab)))
    for i, text in enumerate(texts):
        for g in grams(text):
            if g in vocab:
                x[i, vocab[g]] += 1.0
    return x


COLORS = ("red", "green", "blue", "purple", "yellow", "grey")
OBJECTS = ("ball", "box", "key", "door", "goal")
DIRECTIONS = ("ahead", "behind", "left", "right", "north", "south", "east", "west")


def target_features(texts: list[str]) -> np.ndarray:
    """Where the thing the episode is about is, read from the description: the object the
    mission names (MiniGrid; its nearest match) or the goal (FrozenLake): seen, steps away
    and their square, its direction words. The state variables the return should depend
    on most, so a fit on them is a rough ceiling for what a critic can explain."""
    rows = []
    for text in texts:
        mission = next((ln for ln in text.splitlines() if ln.startswith("My mission")), "")
        words = mission.lower().replace(".", " ").split()
        color = next((w for w in words if w in COLORS), "")
        kind = next((w for w in words if w in OBJECTS), "goal")
        wanted = f"{color} {kind}".strip()
        line = next((ln for ln in text.splitlines()
                     if ln.startswith("- ") and (f"a {wanted}" in ln or f"the {wanted}" in ln)),
                    "")
        steps = next((float(w) for w in line.split() if w.isdigit()), 0.0)
        rows.append([float(bool(line)), steps, steps * steps]
                    + [float(d in line) for d in DIRECTIONS])
    return np.asarray(rows, dtype=np.float64)


def mlp_r2(x_tr: np.ndarray, y_tr: np.ndarray, x_te: np.ndarray, y_te: np.ndarray,
           seed: int = 0) -> float:
    """Held-out R^2 of a small MLP (one hidden layer of 256, early-stopped on a quarter of
    the training part): whether the features carry the return non-linearly."""
    import torch

    g = torch.Generator().manual_seed(seed)
    mu, sd = x_tr.mean(0), x_tr.std(0) + 1e-6
    a = torch.tensor((x_tr - mu) / sd, dtype=torch.float32)
    b = torch.tensor((x_te - mu) / sd, dtype=torch.float32)
    ya, yb = torch.tensor(y_tr, dtype=torch.float32), torch.tensor(y_te, dtype=torch.float32)
    cut = len(a) * 3 // 4
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(a.shape[1], 256), torch.nn.Tanh(),
                              torch.nn.Linear(256, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3, weight_decay=1e-4)
    best, best_state = float("inf"), None
    with torch.enable_grad():  # the caller extracts features under no_grad
        for _ in range(200):
            for idx in torch.randperm(cut, generator=g).split(64):
                opt.zero_grad()
                ((net(a[idx]).squeeze(-1) - ya[idx]) ** 2).mean().backward()
                opt.step()
            with torch.no_grad():
                val = float(((net(a[cut:]).squeeze(-1) - ya[cut:]) ** 2).mean())
            if val < best:
                best, best_state = val, {k: v.clone() for k, v in net.state_dict().items()}
    net.load_state_dict(best_state)
    with torch.no_grad():
        err = float(((net(b).squeeze(-1) - yb) ** 2).mean())
    return 1.0 - err / max(float(yb.var(unbiased=False)), 1e-12)


def attention_r2(seqs: list, y: np.ndarray, train: np.ndarray, seed: int = 0,
                 epochs: int = 300) -> float:
    """Held-out R^2 of an attention-pooling head trained on each state prompt's token hidden
    states (``seqs``: one (L, H) tensor per state): 4 learned softmax poolings over the
    tokens, then an MLP, early-stopped on the last quarter of the training states. Can a
    head that may look at every token (the numbers of the description, say) read what the
    last token does not carry?"""
    import torch

    length = max(q.shape[0] for q in seqs)
    x = torch.zeros(len(seqs), length, seqs[0].shape[1])
    m = torch.zeros(len(seqs), length, dtype=torch.bool)
    for i, q in enumerate(seqs):
        x[i, :q.shape[0]], m[i, :q.shape[0]] = q, True
    idx = np.nonzero(train)[0]
    fit_i, val_i, test_i = idx[:len(idx) * 3 // 4], idx[len(idx) * 3 // 4:], np.nonzero(~train)[0]
    mu, sd = y[fit_i].mean(), y[fit_i].std() + 1e-12
    yt = torch.tensor((y - mu) / sd, dtype=torch.float32)
    torch.manual_seed(seed)
    heads, width, hidden = 4, 64, x.shape[-1]
    norm, key = torch.nn.LayerNorm(hidden), torch.nn.Linear(hidden, heads)
    val = torch.nn.Linear(hidden, width)
    out = torch.nn.Sequential(torch.nn.Linear(heads * width, width), torch.nn.Tanh(),
                              torch.nn.Linear(width, 1))
    mods = torch.nn.ModuleList([norm, key, val, out])

    def predict(ii: np.ndarray) -> torch.Tensor:
        h = norm(x[ii])
        w = key(h).masked_fill(~m[ii][:, :, None], -1e9).softmax(1)  # (B, L, heads)
        return out(torch.einsum("blk,blw->bkw", w, val(h)).flatten(1)).squeeze(-1)

    def r2(ii: np.ndarray) -> float:
        with torch.no_grad():
            p = predict(ii).double().numpy() * sd + mu
        return 1.0 - float(((p - y[ii]) ** 2).mean() / max(y[ii].var(), 1e-12))

    opt = torch.optim.AdamW(mods.parameters(), lr=3e-3, weight_decay=1e-2)
    rng = np.random.default_rng(seed)
    best, best_state = -np.inf, None
    with torch.enable_grad():
        for epoch in range(epochs):
            for batch in np.array_split(rng.permutation(fit_i), max(1, len(fit_i) // 64)):
                opt.zero_grad()
                ((predict(batch) - yt[batch]) ** 2).mean().backward()
                opt.step()
            if epoch % 5 == 4 and (v := r2(val_i)) > best:
                best, best_state = v, {k: t.clone() for k, t in mods.state_dict().items()}
    mods.load_state_dict(best_state)
    return r2(test_i)


def hidden_of(agent, obs: dict, which: str) -> np.ndarray:
    """A hidden state of every state of ``obs``, in batches of 32: ``value_hidden`` (the
    value head's input: the critic's own forward with ``--set critic=adapter``) or
    ``choice_hidden`` (where the actions are predicted)."""
    feats = []
    for i in range(0, len(obs["text"]), 32):
        enc = agent._encode(obs["image"][i:i + 32], list(obs["text"][i:i + 32]))
        out = agent.scorer.score_encoded(enc)
        x = agent.critic_input(out, enc) if which == "value_hidden" else out.choice_hidden
        feats.append(x.detach().numpy())
    return np.concatenate(feats).astype(np.float64)


def value_path_agent(env: str, model: str, opts: dict, seed: int):
    """A fresh agent whose value path can be trained end to end: LoRA adapters on the top
    two layers and the value head, the value input NOT detached (as the default preset)."""
    from vlmagent.agents import make_agent

    return make_agent("vlm", env=env, **{"model": model, **opts, "lora_layers": 2,
                                         "detach_value": False, "policy_head": False,
                                         "seed": seed})


def values_of(agent, obs: dict, ii: np.ndarray) -> np.ndarray:
    """The value head's predictions on the states ``ii`` of ``obs`` (eval mode, no grad)."""
    import torch

    agent.train(False)
    with torch.no_grad():
        p = torch.cat([agent.policy({"image": obs["image"][ii[j:j + 64]],
                                     "text": [obs["text"][k] for k in ii[j:j + 64]]})[1]
                       for j in range(0, len(ii), 64)])
    agent.train(True)
    return p.double().numpy()


def fit_value_path(agent, obs: dict, y: np.ndarray, fit_i: np.ndarray, steps: int, seed: int,
                   check=None) -> None:
    """Adam lr 1e-3, batches of 32 of the states ``fit_i``, squared error to ``y``
    (standardised by the caller); ``check(step)`` every 200 steps."""
    import torch

    yt = torch.tensor(y, dtype=torch.float32)
    params = [p for group in agent.trainable_groups().values() for p in group]
    opt = torch.optim.Adam(params, lr=1e-3)
    rng = np.random.default_rng(seed)
    agent.train(True)
    with torch.enable_grad():
        for step in range(1, steps + 1):
            b = rng.choice(fit_i, 32, replace=False)
            opt.zero_grad()
            batch = {"image": obs["image"][b], "text": [obs["text"][j] for j in b]}
            ((agent.policy(batch)[1] - yt[b]) ** 2).mean().backward()
            opt.step()
            if check is not None and step % 200 == 0:
                check(step)


def tuned_r2(env: str, model: str, opts: dict, obs: dict, y: np.ndarray, train: np.ndarray,
             steps: int, seed: int = 0) -> tuple[float, float]:
    """(held-out R^2, R^2 on the early-stopping states) of the value path
    (:func:`value_path_agent`) trained end to end on the training states for ``steps``
    steps (:func:`fit_value_path`), the step with the best R^2 on the last quarter of the
    training states kept. Can the trunk learn to read the state where its frozen features
    do not?"""
    agent = value_path_agent(env, model, opts, seed)
    idx = np.nonzero(train)[0]
    fit_i, val_i, test_i = idx[:len(idx) * 3 // 4], idx[len(idx) * 3 // 4:], np.nonzero(~train)[0]
    mu, sd = y[fit_i].mean(), y[fit_i].std() + 1e-12

    def r2(ii: np.ndarray) -> float:
        p = values_of(agent, obs, ii) * sd + mu
        return 1.0 - float(((p - y[ii]) ** 2).mean() / max(y[ii].var(), 1e-12))

    best = {"val": -np.inf, "test": float("nan")}

    def check(step: int) -> None:
        if (v := r2(val_i)) > best["val"]:
            best.update(val=v, test=r2(test_i))
            print(f"{env}: tuned value path, step {step}: early-stopping R^2 {v:+.3f}, "
                  f"held-out {best['test']:+.3f}", flush=True)

    fit_value_path(agent, obs, (y - mu) / sd, fit_i, steps, seed, check)
    return best["test"], float(best["val"])


def corpus_tuned(env: str, model: str, opts: dict, obs: dict, y: np.ndarray,
                 train: np.ndarray, samples: int, steps: int, seed: int = 0,
                 sign: float = -1.0) -> dict:
    """The value path (:func:`value_path_agent`) trained end to end on the pretraining
    corpus's states instead of the env's: the ``action`` samples of ``samples`` corpus
    samples (the default corpus, other gridworlds than the benchmarks), their value targets
    (:func:`vlmagent.pretrain.corpus_config.value_target`), ``steps`` steps. Then read on
    the env's states, none of which it saw: a ridge fit of its value input (fitted on the
    training episodes, R^2 on the held-out ones) and its head's own predictions (their
    correlation with ``sign * y``: -1 for a distance, +1 for a return). What a critic
    pretrained with the model, before any RL, would know of the benchmark envs."""
    import torch

    from vlmagent.pretrain.corpus import CorpusConfig, iter_corpus

    agent = value_path_agent(env, model, opts, seed)
    corpus = [s for s in iter_corpus(samples, seed + 17, 224, CorpusConfig())
              if s.task == "action" and s.value is not None]
    cobs = {"image": np.stack([s.image for s in corpus]), "text": [s.description for s in corpus]}
    cy = np.array([s.value for s in corpus])
    held = np.nonzero(~train)[0]

    def check(step: int) -> None:
        if step % 1000 == 0:
            c = float(np.corrcoef(values_of(agent, obs, held), sign * y[held])[0, 1])
            print(f"{env}: corpus-trained value path, step {step}: its head's correlation "
                  f"with the target on the env's held-out states {c:+.3f}", flush=True)

    fit_value_path(agent, cobs, (cy - cy.mean()) / (cy.std() + 1e-12), np.arange(len(cy)),
                   steps, seed, check)
    agent.train(False)
    with torch.no_grad():
        x = hidden_of(agent, obs, "value_hidden")
    p = values_of(agent, obs, held)
    return {"corpus_states": len(cy), "corpus_tune_steps": steps,
            "r2_corpus_tuned": round(ridge_r2(x[train], y[train], x[~train], y[~train]), 3),
            "corpus_tuned_head_corr": round(float(np.corrcoef(p, sign * y[held])[0, 1]), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="fetch")
    parser.add_argument("--model", default="tiny")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=128)
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--target", choices=("mc", "distance"), default="mc",
                        help="mc: each state's Monte Carlo return; distance: the oracle's "
                             "steps to success (no policy noise)")
    parser.add_argument("--episodes", type=int, default=128,
                        help="--target distance: episodes whose states are fitted and scored")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="a VLMConfig field (e.g. model=DIR)")
    parser.add_argument("--attention", action="store_true",
                        help="also an attention-pooling head on every token's hidden state")
    parser.add_argument("--tune", type=int, default=0, metavar="STEPS",
                        help="also the value path trained end to end (LoRA on the top two "
                             "layers + the head) for STEPS steps")
    parser.add_argument("--tune-corpus", type=int, default=0, metavar="SAMPLES",
                        help="with --tune: train the value path on the action states of "
                             "SAMPLES pretraining-corpus samples instead of the env's")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    import torch

    from vlmagent.agents import make_agent
    from vlmagent.agents.config import VLMConfig
    from vlmagent.envs import make_vec_env
    from vlmagent.ppo.rollout import EnvRunner, collect_rollout
    from vlmagent.seeding import seed_everything
    from vlmagent.settings import assignments

    seed_everything(args.seed)
    (opts,) = assignments(args.set, VLMConfig)
    agent = make_agent("vlm", env=args.env, **{"model": args.model, **opts})
    if args.target == "distance":
        with contextlib.redirect_stdout(io.StringIO()):
            obs, y, train = oracle_states(agent, args.env, args.episodes, args.seed)
        n_episodes = args.episodes
    else:
        seeds = [1000 + args.seed * 100 + i for i in range(args.envs)]
        with contextlib.redirect_stdout(io.StringIO()):
            runner = EnvRunner(make_vec_env(args.env, args.envs), seeds)
            rollout = collect_rollout(agent, runner, args.steps)
        done = (rollout.terminated | rollout.truncated).numpy()
        ret, known = mc_returns(rollout.rewards.numpy(), done, rollout.valid.numpy(),
                                args.gamma)
        t_idx, n_idx = np.nonzero(known)
        obs = rollout.flat_obs(t_idx * args.envs + n_idx)
        y = ret[t_idx, n_idx]
        train = n_idx < args.envs // 2
        n_episodes = len(rollout.episodes)
    out = {"env": args.env, "target": args.target, "states": int(len(y)),
           "episodes": n_episodes, "return_std": float(y.std()),
           "machine": f"{platform.machine()} {os.cpu_count()} cores"}
    with torch.no_grad():
        for name in VALUE_INPUTS:
            agent.scorer.value_input = name
            x = hidden_of(agent, obs, "value_hidden")
            r2 = ridge_r2(x[train], y[train], x[~train], y[~train])
            out[f"r2_{name}"] = round(r2, 3)
            nonlinear = mlp_r2(x[train], y[train], x[~train], y[~train], args.seed)
            out[f"r2_{name}_mlp"] = round(nonlinear, 3)
            print(f"{args.env}: value input {name:9s} held-out R^2 {r2:+.3f} "
                  f"(an MLP on it: {nonlinear:+.3f}; {len(y)} states, "
                  f"{n_episodes} episodes)", flush=True)
        agent.scorer.value_input = agent.cfg.value_input
        # The hidden state where the actions are predicted (the policy head's input).
        x = hidden_of(agent, obs, "choice_hidden")
        r2 = ridge_r2(x[train], y[train], x[~train], y[~train])
        out["r2_choice"] = round(r2, 3)
        print(f"{args.env}: the choice token's hidden state held-out R^2 {r2:+.3f}", flush=True)
        words = text_features(list(obs["text"]), train)
        r2 = ridge_r2(words[train], y[train], words[~train], y[~train])
        out["r2_text"] = round(r2, 3)
        print(f"{args.env}: the description's words and word pairs ({words.shape[1]}) "
              f"held-out R^2 {r2:+.3f}", flush=True)
        where = target_features(list(obs["text"]))
        r2 = ridge_r2(where[train], y[train], where[~train], y[~train])
        out["r2_target"] = round(r2, 3)
        out["r2_target_mlp"] = round(
            mlp_r2(where[train], y[train], where[~train], y[~train], args.seed), 3)
        print(f"{args.env}: where the mission's object is (from the description) held-out "
              f"R^2 {r2:+.3f} (an MLP: {out['r2_target_mlp']:+.3f}), a rough ceiling",
              flush=True)
        if args.attention:
            seqs = []
            for i in range(0, len(y), 32):
                enc = agent._encode(obs["image"][i:i + 32], list(obs["text"][i:i + 32]))
                hidden = agent.scorer.forward.packed_hidden(enc)[0]
                seqs += [hidden[b, :enc.value_pos[b] + 1].float().clone()
                         for b in range(enc.batch_size)]
            out["r2_attention"] = round(attention_r2(seqs, y, train, args.seed), 3)
            print(f"{args.env}: an attention-pooling head on every token's hidden state "
                  f"held-out R^2 {out['r2_attention']:+.3f}", flush=True)
        pred = []
        for i in range(0, len(y), 32):
            idx = np.arange(i, min(i + 32, len(y)))
            batch = {k: (v[idx] if isinstance(v, np.ndarray) else [v[j] for j in idx])
                     for k, v in obs.items()}
            pred.append(agent.value(batch).double().numpy())
        p_all = np.concatenate(pred)
        p, yt = p_all[~train], y[~train]
    shipped = "shipped" if agent.value_head_source is not None else "random"
    out.update(head=shipped, head_mean=round(float(p.mean()), 3))
    if args.target == "distance":  # the head predicts a value, not a distance
        rank = float(np.corrcoef(p, -yt)[0, 1]) if p.std() > 0 else float("nan")
        out["head_rank"] = round(rank, 3)
        # Its one number read on the distance's scale: a line fitted on the training
        # states, scored on the held-out ones.
        line = ridge_r2(p_all[train, None], y[train], p[:, None], yt)
        out["r2_head_line"] = round(line, 3)
        print(f"{args.env}: the {shipped} value head's own predictions against minus the "
              f"distance: correlation {rank:+.3f}; a line from them to the distance, fitted "
              f"on the training states: held-out R^2 {line:+.3f}")
    else:
        r2_head = 1.0 - float(((p - yt) ** 2).mean() / max(yt.var(), 1e-12))
        out.update(r2_head=round(r2_head, 3), return_mean=round(float(yt.mean()), 3))
        print(f"{args.env}: the {shipped} value head's own predictions held-out R^2 "
              f"{r2_head:+.3f} (mean {p.mean():.3f}, return mean {yt.mean():.3f})")
    if args.tune and args.tune_corpus:
        out.update(corpus_tuned(args.env, args.model, opts, obs, y, train, args.tune_corpus,
                                args.tune, args.seed,
                                -1.0 if args.target == "distance" else 1.0))
        print(f"{args.env}: the value path trained on {out['corpus_states']} corpus states "
              f"({args.tune} steps): its input's held-out R^2 {out['r2_corpus_tuned']:+.3f}, "
              f"its head's correlation with the target {out['corpus_tuned_head_corr']:+.3f}",
              flush=True)
    elif args.tune:
        r2, early = tuned_r2(args.env, args.model, opts, obs, y, train, args.tune, args.seed)
        out.update(r2_tuned=round(r2, 3), r2_tuned_early_stop=round(early, 3),
                   tune_steps=args.tune)
        print(f"{args.env}: the value path trained end to end ({args.tune} steps) held-out "
              f"R^2 {r2:+.3f} (early-stopping states {early:+.3f})", flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
