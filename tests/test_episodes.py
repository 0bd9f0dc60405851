"""The shared episode loop's sampling policy (used by bench/advantage.py and bench/capacity.py)."""

import torch

from vlmagent.agents import make_agent
from vlmagent.envs import make_env
from vlmagent.episodes import play_episodes, sampling


def test_sampling_draws_each_action_from_the_policy_with_the_one_generator():
    agent = make_agent("random", env="frozenlake")
    envs = [make_env("frozenlake") for _ in range(3)]
    seeds = [11, 12, 13, 14]
    played = play_episodes(envs, seeds, sampling(agent, torch.Generator().manual_seed(5)),
                           observations=False)
    assert [ep.seed for ep in played] == seeds
    assert all(st.obs is None and st.info is None for ep in played for st in ep.steps)
    # Replaying with the same generator seed gives the same episodes, step for step.
    again = play_episodes(envs, seeds, sampling(agent, torch.Generator().manual_seed(5)))
    assert [[st.action for st in ep.steps] for ep in again] == \
        [[st.action for st in ep.steps] for ep in played]
    # A different generator seed gives other actions (uniform over 4 actions, 4 episodes).
    other = play_episodes(envs, seeds, sampling(agent, torch.Generator().manual_seed(6)))
    assert [[st.action for st in ep.steps] for ep in other] != \
        [[st.action for st in ep.steps] for ep in played]
    # Every draw is a multinomial of the agent's probabilities on that generator: the first
    # batch's actions are the first draws.
    rng = torch.Generator().manual_seed(5)
    probs = agent.action_probs({"text": ["x"] * 3})
    first = [int(torch.multinomial(probs[i], 1, generator=rng)) for i in range(3)]
    assert [ep.steps[0].action for ep in played[:3]] == first
