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
from jax.flatten_util import ravel_pytree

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
    in [-1, 1] (clipped; by `np.maximum` / `np.minimum`, which cost a fraction of
    `np.clip` on a step's few values)."""
    return np.minimum(np.maximum((np.asarray(action, dtype=np.float64) + 1.0) * 0.5, 0.0), 1.0)


def _checked(action, shape) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"action: expected shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action: must be finite, got {a.tolist()}")
    return activation(a)


def _obs(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


def _download(x: jax.Array) -> np.ndarray:
    """`x` on the host: the one device-to-host transfer of a step, allowed for it alone
    (as `_call` allows the upload). `np.asarray` costs ~15 us here where
    `jax.device_get`, which first starts an asynchronous copy, costs ~57 us."""
    with jax.transfer_guard_device_to_host("allow"):
        return np.asarray(x)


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


# The functional env's static settings (each value compiles its own step), which the
# adapters take among their keyword arguments; the rest go to `make_params`.
STATIC = ("n_sub", "n_jac", "max_delay")


def _make(task: str, params, overrides):
    _refuse_fork()
    if task not in ENVS:
        raise ValueError(f"task: expected one of {sorted(ENVS)}, got {task!r}")
    env = ENVS[task](**{k: overrides.pop(k) for k in STATIC if k in overrides})
    if params is None:
        params = env.make_params(**overrides) if overrides else env.default_params
    elif overrides:
        raise TypeError(f"{sorted(overrides)[0]}: give it to env.make_params, not beside params=")
    return env, params


def _check_params(env, params) -> None:
    """A ValueError unless `params` suits `env` beyond its layout: a delay above the
    env's `max_delay` would be clamped by the traced lookup, not refused."""
    delay = params.delay
    if not isinstance(delay, jax.core.Tracer) and float(np.max(delay)) > env.max_delay:
        raise ValueError(
            f"params: delay = {float(np.max(delay)):g} control steps > the env's "
            f"max_delay = {env.max_delay}"
        )


def _compiled(name: str, fn, args, env, layout, num_envs: int = 0):
    """`fn` compiled for `args` through jaxphal's cache of compiled programs: every env
    instance of the same task, options and shapes shares one executable, in this process
    and (where it holds no host callback) in the next. `layout`: the trees packed into
    `args` (their structure is part of the key)."""
    from jaxphal.cache import compiled, signature

    static = (repr(env), num_envs, signature(layout))
    return compiled(f"env_{name}", jax.jit(fn), args, static=static)


def _call(step, carry, action: np.ndarray, params):
    """`step(carry, action, params)` with the action uploaded as the call's argument: the
    one host-to-device transfer of a step, allowed for this call alone (an explicit
    `jax.device_put` costs ~70 us here, more than the rest of the dispatch)."""
    with jax.transfer_guard_host_to_device("allow"):
        return step(carry, action, params)


def _layout(tree):
    """The tree structure, shapes and dtypes of `tree` (what a compiled program fixes)."""
    leaves, structure = jax.tree_util.tree_flatten(tree)
    return structure, [(np.shape(x), jnp.result_type(x)) for x in leaves]


class _Packing:
    """The adapters' lean dispatch: the params and the (key, env state) pair live on the
    device as one float64 vector each (`ravel_pytree`), so a step is one call of one
    compiled program with three array arguments, and its observation, reward, flags and
    info come back as one array, in one transfer each way (a step runs under
    `jax.transfer_guard("disallow")`: the action's upload is allowed for its call alone,
    the download too, by `_download`). Passing the trees themselves cost ~1.4 us
    per leaf and call (~140 us for the phalange's ~100 leaves), splitting the key outside
    ~200 us, and a transfer per returned value ~70 us: a Gymnasium step took ~3x what
    it takes now.
    """

    def __init__(self, env, params, state_shape, info_keys):
        self.params, self.unravel_params = ravel_pytree(params)
        self.params_layout = _layout(params)
        zeros = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype), state_shape)
        self.unravel_carry = ravel_pytree((jax.random.PRNGKey(0), zeros))[1]
        self.info_keys = sorted(k for k in info_keys if k != "final_observation")
        self.obs_size = env.obs_size
        self.layout = (params, state_shape)

    def flat_params(self, params) -> jax.Array:
        """`params` as the vector the compiled programs take (no recompile): they must
        have the tree, shapes and dtypes of the params the env was made with."""
        if _layout(params) != self.params_layout:
            raise ValueError(
                "params: expected an EnvParams with the tree, shapes and dtypes of the env's "
                "own (make a new env for other ones)"
            )
        return ravel_pytree(params)[0]

    def carry(self, key, state) -> jax.Array:
        return ravel_pytree((key, state))[0]

    def pack(self, obs, reward, terminated, truncated, info) -> jax.Array:
        """One float64 array [..., obs | reward, terminated, truncated | info values |
        the final observation, where info has one (the vector env's)]."""
        scalars = [reward, terminated, truncated] + [info[k] for k in self.info_keys]
        scalars = jnp.stack([jnp.asarray(x, jnp.float64) for x in scalars], axis=-1)
        final = [info["final_observation"]] if "final_observation" in info else []
        return jnp.concatenate([obs, scalars, *final], axis=-1, dtype=jnp.float64)

    def unpack(self, out: np.ndarray):
        """(obs, reward, terminated, truncated, info) of `pack`'s array, on the host:
        observations float32, info["termination_reason"] a name of `REASONS` (one env)
        or an int (a batch)."""
        n, m = self.obs_size, 3 + len(self.info_keys)
        if out.ndim == 1:  # Python numbers from one `tolist` (an index each: ~13 us more)
            scalars = out[n : n + m].tolist()
            info = dict(zip(self.info_keys, scalars[3:], strict=True))
            info["termination_reason"] = REASONS[int(info["termination_reason"])]
            reward, terminated, truncated = scalars[0], scalars[1] > 0, scalars[2] > 0
        else:
            info = {k: out[:, n + 3 + i] for i, k in enumerate(self.info_keys)}
            info["termination_reason"] = info["termination_reason"].astype(np.int32)
            reward, terminated, truncated = out[:, n], out[:, n + 1] > 0, out[:, n + 2] > 0
        if out.shape[-1] > n + m:
            info["final_observation"] = _obs(out[..., n + m :])
        return _obs(out[..., :n]), reward, terminated, truncated, info


class _Adapter:
    """What both adapters share: the settable `params` and the read-only `state`."""

    @property
    def params(self):
        """The functional env's `EnvParams`. Setting it takes effect from the next `reset`
        or `step`, without recompiling; it must have the tree, shapes and dtypes of the
        env's own (`env.make_params(...)` of the same env gives such)."""
        return self._params

    @params.setter
    def params(self, value):
        _check_params(self.env, value)
        if hasattr(self, "_packing"):
            self._packing.params = self._packing.flat_params(value)
        self._params = value

    @property
    def state(self):
        """The functional env's state (an `EnvState`, batched in the vector env; None
        before `reset`)."""
        return None if self._carry is None else self._packing.unravel_carry(self._carry)[1]


class PhalangeGymEnv(_Adapter, gym.Env):
    """One functional env behind the Gymnasium API (`gymnasium.make("jaxphal/...-v0")`).

    Keyword arguments: `task` (a name of `ENVS`, e.g. "PhalangeTrack"), `render_mode`
    (None | "rgb_array" | "human"), `params` (an `EnvParams`), the functional env's
    static settings `n_sub`, `n_jac`, `max_delay` (e.g. `n_sub=8`, finer integration),
    or overrides of `make_params` (e.g. `dt=0.005`, `horizon=8.0`).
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
        self._carry = None
        self._renderer = None
        self._compile()

    def _compile(self):
        env, params, key = self.env, self.params, jax.random.PRNGKey(0)
        state = jax.eval_shape(env.reset, key, params)[1]
        action = jax.ShapeDtypeStruct(self.action_space.shape, jnp.float64)
        info = jax.eval_shape(env.info_like, state, params)
        pk = self._packing = _Packing(env, params, state, info)

        def reset(key, p):
            key, k = jax.random.split(key)
            obs, state = env.reset(k, pk.unravel_params(p))
            return pk.carry(key, state), obs.astype(jnp.float64)

        def step(carry, action, p):
            key, state = pk.unravel_carry(carry)
            key, k = jax.random.split(key)
            obs, state, *out = env.step_env(k, state, action, pk.unravel_params(p))
            return pk.carry(key, state), pk.pack(obs, *out)

        args = (key, pk.params)
        self._reset = _compiled("reset", reset, args, env, pk.layout)
        args = (jax.eval_shape(reset, *args)[0], action, pk.params)
        self._step = _compiled("step", step, args, env, pk.layout)

    def __getstate__(self):
        """Picklable (for `pickle`, multiprocessing, checkpoints of a whole env): the
        compiled programs and the renderer stay behind and are rebuilt on unpickling
        (from the cache of compiled programs: no recompile)."""
        state = dict(self.__dict__)
        for name in ("_reset", "_step", "_packing"):
            state.pop(name)
        state["_renderer"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._compile()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._carry, obs = self._reset(reset_key(self.np_random), self._packing.params)
        return _obs(_download(obs)), {"t": 0.0}

    def step(self, action):
        if self._carry is None:
            raise RuntimeError("step() before reset()")
        a = _checked(action, self.action_space.shape)
        self._carry, out = _call(self._step, self._carry, a, self._packing.params)
        obs, reward, term, trunc, info = self._packing.unpack(_download(out))
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), bool(term), bool(trunc), info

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


class PhalangeVectorEnv(_Adapter, VectorEnv):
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
        self._carry = None
        self._compile()

    def _compile(self):
        env, params, n = self.env, self.params, self.num_envs
        key = jax.random.PRNGKey(0)
        vreset = jax.vmap(env.reset, (0, None))
        vstep = jax.vmap(env.step, (0, 0, 0, None))
        state = jax.eval_shape(vreset, jax.random.split(key, n), params)[1]
        actions = jax.ShapeDtypeStruct(self.action_space.shape, jnp.float64)  # activations
        info = jax.eval_shape(env.info_like, jax.eval_shape(env.reset, key, params)[1], params)
        pk = self._packing = _Packing(env, params, state, info)

        def reset(key, p):
            key, k = jax.random.split(key)
            obs, state = vreset(jax.random.split(k, n), pk.unravel_params(p))
            return pk.carry(key, state), obs.astype(jnp.float64)

        def step(carry, actions, p):
            key, state = pk.unravel_carry(carry)
            key, sub = jax.random.split(key)
            obs, state, *out = vstep(jax.random.split(sub, n), state, actions, pk.unravel_params(p))
            return pk.carry(key, state), pk.pack(obs, *out)

        args = (key, pk.params)
        self._reset = _compiled("vector_reset", reset, args, env, pk.layout, n)
        args = (jax.eval_shape(reset, *args)[0], actions, pk.params)
        self._step = _compiled("vector_step", step, args, env, pk.layout, n)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._carry, obs = self._reset(reset_key(self.np_random), self._packing.params)
        return _obs(_download(obs)), {}

    def step(self, actions):
        if self._carry is None:
            raise RuntimeError("step() before reset()")
        a = _checked(actions, self.action_space.shape)
        self._carry, out = _call(self._step, self._carry, a, self._packing.params)
        obs, reward, term, trunc, info = self._packing.unpack(_download(out))
        every = np.ones(self.num_envs, bool)
        infos = {}
        for k, v in info.items():
            if k != "final_observation":
                infos.update({k: v, f"_{k}": every})
        infos.update(final_obs=info["final_observation"], _final_obs=term | trunc)
        return obs, reward, term, trunc, infos
