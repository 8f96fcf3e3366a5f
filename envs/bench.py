"""Env throughput: `bench_env(args)` (the `env` section of `jaxphal bench`).

Three ways of stepping PhalangeTrack with uniform random actions, best of
`args.repeats`, compile excluded:
- one Gymnasium env (`gymnasium.make`, Python loop, one jitted step per call);
- a 64-env vector env (`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`);
- the JAX-native env, 256 envs (`vmap`) for 100 control intervals inside one `lax.scan`.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import numpy as np

from jaxphal.bench import best_of

from . import IDS
from ._env import PhalangeTrack

TARGETS = {
    "gymnasium, 1 env": 200.0,
    "gymnasium vector, 64 envs": 5_000.0,
    "JAX-native, 256 envs in lax.scan": 10_000.0,
}


def bench_env(args) -> dict:
    repeats = getattr(args, "repeats", 3)
    rows = {}
    rng = np.random.default_rng(0)

    env = gym.make(IDS["PhalangeTrack"])
    env.reset(seed=0)
    n1 = 200
    acts = rng.uniform(-0.9, -0.7, (n1, 4))  # activations 0.05-0.15, near the pre-tension

    def single():
        for a in acts:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()

    env.step(acts[0])  # compile
    rows["gymnasium, 1 env"] = {"steps": n1, "seconds": best_of(single, repeats)}
    env.close()

    venv = gym.make_vec(IDS["PhalangeTrack"], num_envs=64, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    n2 = 50
    vacts = rng.uniform(-0.9, -0.7, (n2, 64, 4))

    def vector():
        for a in vacts:
            venv.step(a)

    venv.step(vacts[0])
    rows["gymnasium vector, 64 envs"] = {"steps": n2 * 64, "seconds": best_of(vector, repeats)}
    venv.close()

    fenv = PhalangeTrack()
    params = fenv.default_params
    n_envs, n3 = 256, 100

    @jax.jit
    def run(key):
        obs, state = jax.vmap(fenv.reset, (0, None))(jax.random.split(key, n_envs), params)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.uniform(ka, (n_envs, 4), minval=0.05, maxval=0.15)
            obs, s, r, te, tr, _ = jax.vmap(fenv.step, (0, 0, 0, None))(
                jax.random.split(ks, n_envs), s, a, params
            )
            return s, r

        return jax.lax.scan(body, state, jax.random.split(key, n3))[1]

    key = jax.random.PRNGKey(0)
    jax.block_until_ready(run(key))
    rows["JAX-native, 256 envs in lax.scan"] = {
        "steps": n_envs * n3,
        "seconds": best_of(lambda: jax.block_until_ready(run(key)), repeats),
    }

    print(
        f"\n== env: PhalangeTrack, random activations in [0.05, 0.15], dt = "
        f"{float(params.dt) * 1e3:g} ms, best of {repeats}"
    )
    print(f"{'':34s} {'env steps':>10s} {'seconds':>9s} {'env-steps/s':>12s} {'target':>9s}")
    for label, r in rows.items():
        r["steps_per_s"] = r["steps"] / r["seconds"]
        r["target"] = TARGETS[label]
        ok = "ok" if r["steps_per_s"] >= r["target"] else "BELOW"
        print(
            f"{label:34s} {r['steps']:10d} {r['seconds']:9.3f} {r['steps_per_s']:12.0f} "
            f"{r['target']:9.0f} {ok}"
        )
    return rows
