"""Gymnasium adapters: a thin `gymnasium.Env` and a `vmap`-backed `VectorEnv`.

Both hold only a PRNG key, the functional env state and the params, and call the
jitted functional `reset`/`step` (gymnax `wrappers/gym.py` style), so their
trajectories are the functional env's exactly. Spaces are the normalised float32 ones
RL libraries expect: an action x in [-1, 1]^n (n MTUs; (num_envs, n) for the vector
env) is the activation a = (x + 1) / 2 of the functional env, values outside are
clipped, NaN or inf raises `ValueError`; observations are the functional env's, cast to
float32 (every block is O(1), clipped to +-100).
Keys: `reset(seed=s)` seeds `np_random`, and the episode key is
`reset_key(np_random)`; the step keys are split from it, so a seed fixes everything.
"""

from __future__ import annotations

import os

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ._env import OBS_LIMIT, PHALANGE_ENVS, REASONS
from ._finger import FINGER_ENVS

ENVS = {**PHALANGE_ENVS, **FINGER_ENVS}  # task name -> functional env class


def reset_key(np_random: np.random.Generator) -> jax.Array:
    """The JAX key of an episode, drawn from the Gymnasium generator."""
    return jax.random.PRNGKey(int(np_random.integers(0, 2**62)))


def _spaces(env):
    obs = spaces.Box(-OBS_LIMIT, OBS_LIMIT, (env.obs_size,), np.float32)
    act = spaces.Box(-1.0, 1.0, (env.num_actions,), np.float32)
    return obs, act


def activation(action) -> np.ndarray:
    """The functional env's activation a = (x + 1) / 2 in [0, 1] of a Gymnasium action x
    in [-1, 1] (clipped)."""
    return np.clip((np.asarray(action, dtype=np.float64) + 1.0) / 2.0, 0.0, 1.0)


def _checked(action, shape) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"action: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action: must be finite, got {a.tolist()}")
    return activation(a)


def _obs(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


# The process that first imported this module (a forked child inherits the value).
_PID = os.getpid()


def _refuse_fork() -> None:
    """A child forked after JAX started its threads deadlocks on its first JAX call (as
    `gym.make_vec(..., vectorization_mode="async")` does with the default fork context on
    Linux): refuse with a clear error instead of hanging."""
    from jax._src import xla_bridge  # no public test for "JAX has started" (jax 0.10)

    if os.getpid() != _PID and xla_bridge.backends_are_initialized():
        raise RuntimeError(
            "jaxphal envs cannot run in a process forked after JAX started (it deadlocks); "
            "use gym.make_vec(..., vectorization_mode='async', "
            "vector_kwargs={'context': 'spawn'}) or vectorization_mode='vector_entry_point'"
        )


def _make(task: str, params, overrides):
    _refuse_fork()
    if task not in ENVS:
        raise ValueError(f"task: expected one of {sorted(ENVS)}, got {task!r}")
    env = ENVS[task]()
    if params is None:
        params = env.make_params(**overrides) if overrides else env.default_params
    return env, params


def _compiled(name: str, fn, args, env, num_envs: int = 0):
    """`fn` compiled for `args` through jaxphal's cache of compiled programs: every env
    instance of the same task, options and shapes shares one executable, in this process
    and (where it holds no host callback) in the next."""
    from jaxphal.cache import compiled

    return compiled(f"env_{name}", jax.jit(fn), args, static=(repr(env), num_envs))


class PhalangeGymEnv(gym.Env):
    """One functional env behind the Gymnasium API (`gymnasium.make("jaxphal/...-v0")`).

    Keyword arguments: `task` (a name of `ENVS`, e.g. "PhalangeTrack"), `render_mode`
    (None | "rgb_array" | "human"), `params` (an `EnvParams`), or overrides of
    `make_params` (e.g. `dt=0.005`, `horizon=8.0`).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 25}

    def __init__(
        self, task: str = "PhalangeTrack", render_mode: str | None = None, params=None, **overrides
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.env, self.params = _make(task, params, overrides)
        self.observation_space, self.action_space = _spaces(self.env)
        self.render_mode = render_mode
        self._compile()
        self._key = None
        self.state = None
        self._renderer = None

    def _compile(self):
        key = jax.random.PRNGKey(0)
        self._reset = _compiled("reset", self.env.reset, (key, self.params), self.env)
        state = jax.eval_shape(self.env.reset, key, self.params)[1]
        action = jax.ShapeDtypeStruct(self.action_space.shape, jnp.float64)
        self._step = _compiled(
            "step", self.env.step_env, (key, state, action, self.params), self.env
        )

    def __getstate__(self):
        """Picklable (for `pickle`, multiprocessing, checkpoints of a whole env): the
        compiled programs and the renderer stay behind and are rebuilt on unpickling
        (from the cache of compiled programs: no recompile)."""
        state = dict(self.__dict__)
        for name in ("_reset", "_step"):
            state.pop(name)
        state["_renderer"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._compile()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._key, k = jax.random.split(reset_key(self.np_random))
        obs, self.state = self._reset(k, self.params)
        return _obs(obs), {"t": 0.0}

    def step(self, action):
        if self.state is None:
            raise RuntimeError("step() before reset()")
        a = _checked(action, self.action_space.shape)
        self._key, k = jax.random.split(self._key)
        obs, self.state, reward, term, trunc, info = self._step(
            k, self.state, jnp.asarray(a), self.params
        )
        info = {k: float(v) for k, v in info.items()}
        info["termination_reason"] = REASONS[int(info["termination_reason"])]
        if self.render_mode == "human":
            self.render()
        return _obs(obs), float(reward), bool(term), bool(trunc), info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn(
                "render() without a render_mode; pass render_mode='rgb_array' to make()"
            )
            return None
        if self.state is None:
            raise RuntimeError("render() before reset()")
        from ._render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.render_mode)
        return self._renderer.draw(self.env, self.state, self.params)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class PhalangeVectorEnv(VectorEnv):
    """`num_envs` functional envs stepped by one jitted `vmap`
    (`gymnasium.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point")`).

    Auto-reset in the same step (`AutoresetMode.SAME_STEP`): where an episode ends
    the returned observation is the next episode's first, and `infos["final_obs"]`
    (masked by `infos["_final_obs"]`) holds the last one.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, task: str = "PhalangeTrack", params=None, **overrides):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs: must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.env, self.params = _make(task, params, overrides)
        self.single_observation_space, self.single_action_space = _spaces(self.env)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = None
        key = jax.random.PRNGKey(0)
        keys = jax.random.split(key, self.num_envs)
        reset = jax.vmap(self.env.reset, (0, None))
        self._reset = _compiled("vector_reset", reset, (keys, self.params), self.env, self.num_envs)
        state = jax.eval_shape(reset, keys, self.params)[1]
        actions = jax.ShapeDtypeStruct(self.action_space.shape, jnp.float64)  # activations
        self._step = _compiled(
            "vector_step",
            self._step_split,
            (key, state, actions, self.params),
            self.env,
            self.num_envs,
        )
        self._key = None
        self.state = None

    def _step_split(self, key, state, actions, params):
        key, sub = jax.random.split(key)
        keys = jax.random.split(sub, self.num_envs)
        out = jax.vmap(self.env.step, (0, 0, 0, None))(keys, state, actions, params)
        return key, out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._key, k = jax.random.split(reset_key(self.np_random))
        obs, self.state = self._reset(jax.random.split(k, self.num_envs), self.params)
        return _obs(obs), {}

    def step(self, actions):
        if self.state is None:
            raise RuntimeError("step() before reset()")
        a = _checked(actions, self.action_space.shape)
        self._key, (obs, self.state, reward, term, trunc, info) = self._step(
            self._key, self.state, jnp.asarray(a), self.params
        )
        term, trunc = np.array(term), np.array(trunc)
        done = term | trunc
        every = np.ones(self.num_envs, bool)
        infos = {}
        for k, v in info.items():
            if k != "final_observation":
                infos.update({k: np.array(v), f"_{k}": every})
        infos.update(final_obs=_obs(info["final_observation"]), _final_obs=done)
        return _obs(obs), np.array(reward), term, trunc, infos
