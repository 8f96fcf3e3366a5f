"""MyoSuite's finger env timed as `jaxphal.envs.bench` times jaxphal's: run by
`jaxphal bench --only env --peer-python PY` with the interpreter of MyoSuite's own venv
(MyoSuite 3 needs gymnasium < 1.3), so it imports neither jaxphal nor JAX.

    PY _peer_myosuite.py ENV_ID STEPS VEC_STEPS

prints one JSON object: ``ready_s`` (import, make, reset and first step), ``dt`` [s],
and env steps and seconds for one Gymnasium env, a synchronous vector env of 64 and an
asynchronous one of one env per core (the best-of is taken across rounds by the caller).
Uniform random actions in the env's own [-1, 1]; an ended episode is reset, as in
jaxphal's loop.
"""

import json
import os
import sys
import time

t_start = time.perf_counter()
import gymnasium as gym  # noqa: E402
import myosuite  # noqa: E402, F401  (registers the myo* ids)
import numpy as np  # noqa: E402


def _time_single(env_id: str, steps: int, rng) -> dict:
    env = gym.make(env_id)
    env.reset(seed=0)
    acts = rng.uniform(-1.0, 1.0, (steps, *env.action_space.shape)).astype(np.float32)
    env.step(acts[0])
    ready = time.perf_counter() - t_start
    t = time.perf_counter()
    for a in acts:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    seconds = time.perf_counter() - t
    dt = float(env.unwrapped.dt)
    env.close()
    return dict(ready_s=ready, dt=dt, single=dict(steps=steps, seconds=seconds))


def _time_vector(env_id: str, n: int, mode: str, steps: int, rng) -> dict:
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode=mode)
    venv.reset(seed=0)
    acts = rng.uniform(-1.0, 1.0, (steps, *venv.action_space.shape)).astype(np.float32)
    venv.step(acts[0])
    t = time.perf_counter()
    for a in acts:
        venv.step(a)  # (Gymnasium's vector envs reset ended members themselves)
    seconds = time.perf_counter() - t
    venv.close()
    return dict(steps=steps * n, seconds=seconds, num_envs=n, mode=mode)


def main(env_id: str, steps: int, vec_steps: int) -> None:
    rng = np.random.default_rng(0)
    out = _time_single(env_id, steps, rng)
    cores = len(os.sched_getaffinity(0))
    out["sync"] = _time_vector(env_id, 64, "sync", vec_steps, rng)
    out["async"] = _time_vector(env_id, cores, "async", vec_steps * 64 // cores, rng)
    out["versions"] = {"myosuite": myosuite.__version__, "gymnasium": gym.__version__}
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))
