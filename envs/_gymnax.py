"""A functional env as a gymnax `Environment` (gymnax is optional: imported on use).

gymnax's `Environment.step` auto-resets around `step_env` (obs, state, reward,
terminated, info) and takes the time limit from `is_truncated`, so its wrappers
(`LogWrapper`, `GymnaxToGymWrapper`, ...) and PureJaxRL-style loops run on it unchanged.
Observations and rewards come in `dtype` (float32 by default, what gymnax's own envs and
wrappers carry: `LogWrapper` sums rewards into a float32 in `lax.scan`); the plant stays
float64 inside.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp

from ._env import OBS_LIMIT


def as_gymnax(env, dtype=jnp.float32):
    """`env` (a `PhalangeEnv`) behind gymnax's `Environment` API; actions are activations
    in [0, 1]^n, as for the functional env."""
    try:
        from gymnax.environments import environment, spaces
    except ImportError as e:
        raise ImportError("as_gymnax needs gymnax (pip install gymnax)") from e
    return _adapter(environment.Environment, spaces)(env, dtype)


@functools.cache
def _adapter(base: type, spaces):
    class GymnaxPhalangeEnv(base):
        def __init__(self, env, dtype):
            super().__init__()
            self.env, self.dtype = env, dtype

        @property
        def default_params(self):
            return self.env.default_params

        def step_env(self, key, state, action, params):
            a = jnp.asarray(action, jnp.float64)
            obs, state, reward, terminated, _, info = self.env.step_env(key, state, a, params)
            return obs.astype(self.dtype), state, reward.astype(self.dtype), terminated, info

        def reset_env(self, key, params):
            obs, state = self.env.reset(key, params)
            return obs.astype(self.dtype), state

        def is_truncated(self, state, params):
            return state.steps >= self.env.num_steps(params)

        def observation_space(self, params):
            return spaces.Box(-OBS_LIMIT, OBS_LIMIT, (self.env.obs_size,), self.dtype)

        def action_space(self, params):
            return spaces.Box(0.0, 1.0, (self.env.num_actions,), self.dtype)

        @property
        def name(self) -> str:
            return self.env.name

        @property
        def num_actions(self) -> int:
            return self.env.num_actions

    return GymnaxPhalangeEnv
