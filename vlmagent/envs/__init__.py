"""Image+text gridworlds: ``make_env``, ``make_vec_env``, ``env_names``, ``action_names``."""

from vlmagent.envs.registry import (
    ENVS,
    action_names,
    env_names,
    make_env,
    make_vec_env,
    register_envs,
    resolve,
)

register_envs()

__all__ = [
    "ENVS",
    "action_names",
    "env_names",
    "make_env",
    "make_vec_env",
    "register_envs",
    "resolve",
]
