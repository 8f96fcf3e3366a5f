"""Env throughput: `bench_env(args)` (the `env` section of `jaxphal bench`).

Per task (PhalangeTrack, FingerTrack), three ways of stepping it with uniform random
activations near the start equilibrium, best of `args.repeats`, compile excluded:
- one Gymnasium env (`gymnasium.make`, Python loop, one jitted step per call);
- a 64-env vector env (`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`);
- the JAX-native env, 256 envs (`vmap`) inside one `lax.scan`.
Reported in env steps per second and simulated seconds per wall second.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import numpy as np

from jaxphal.bench import best_of

from . import IDS
from ._gym import ENVS

LABELS = ("gymnasium, 1 env", "gymnasium vector, 64 envs", "JAX-native, 256 envs in lax.scan")
# Env steps/s the phalange must reach (none set for the finger yet).
TARGETS = {"PhalangeTrack": dict(zip(LABELS, (200.0, 5_000.0, 10_000.0), strict=True))}
# Steps per round: one env, vector env (x 64), JAX-native (x 256): the finger's cost
# ~20x more a step (a Jacobian per millisecond of its 81-state plant).
SIZES = {"PhalangeTrack": (200, 50, 100), "FingerTrack": (50, 5, 5)}


def bench_env(args, tasks=("PhalangeTrack", "FingerTrack")) -> dict:
    return {task: _bench_task(task, getattr(args, "repeats", 3)) for task in tasks}


def _bench_task(task: str, repeats: int) -> dict:
    rows = {}
    rng = np.random.default_rng(0)
    n1, n2, n3 = SIZES[task]
    fenv = ENVS[task]()
    params = fenv.default_params
    a0 = 2.0 * np.asarray(params.a0) - 1.0  # the start activations as Gymnasium actions

    def near_start(*shape):
        return np.clip(a0 + rng.uniform(-0.1, 0.1, (*shape, fenv.num_actions)), -1.0, 1.0)

    env = gym.make(IDS[task])
    env.reset(seed=0)
    acts = near_start(n1)

    def single():
        for a in acts:
            _, _, term, trunc, _ = env.step(a)
            if term or trunc:
                env.reset()

    env.step(acts[0])  # compile
    rows[LABELS[0]] = {"steps": n1, "seconds": best_of(single, repeats)}
    env.close()

    venv = gym.make_vec(IDS[task], num_envs=64, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    vacts = near_start(n2, 64)

    def vector():
        for a in vacts:
            venv.step(a)

    venv.step(vacts[0])
    rows[LABELS[1]] = {"steps": n2 * 64, "seconds": best_of(vector, repeats)}
    venv.close()

    n_envs = 256
    lo, hi = (
        np.clip(np.asarray(params.a0) - 0.05, 0, 1),
        np.clip(np.asarray(params.a0) + 0.05, 0, 1),
    )

    @jax.jit
    def run(key):
        obs, state = jax.vmap(fenv.reset, (0, None))(jax.random.split(key, n_envs), params)

        def body(s, k):
            ka, ks = jax.random.split(k)
            a = jax.random.uniform(ka, (n_envs, fenv.num_actions), minval=lo, maxval=hi)
            obs, s, r, te, tr, _ = jax.vmap(fenv.step, (0, 0, 0, None))(
                jax.random.split(ks, n_envs), s, a, params
            )
            return s, r

        return jax.lax.scan(body, state, jax.random.split(key, n3))[1]

    key = jax.random.PRNGKey(0)
    jax.block_until_ready(run(key))
    rows[LABELS[2]] = {
        "steps": n_envs * n3,
        "seconds": best_of(lambda: jax.block_until_ready(run(key)), repeats),
    }

    dt = float(params.dt)
    print(
        f"\n== env: {task}, random activations within 0.05 of the start's, dt = "
        f"{dt * 1e3:g} ms, best of {repeats}"
    )
    print(
        f"{'':34s} {'env steps':>10s} {'seconds':>9s} {'env-steps/s':>12s} "
        f"{'sim s/wall s':>12s} {'target':>9s}"
    )
    for label, r in rows.items():
        r["steps_per_s"] = r["steps"] / r["seconds"]
        r["sim_per_wall"] = r["steps_per_s"] * dt
        r["target"] = TARGETS.get(task, {}).get(label)
        verdict = (
            "" if r["target"] is None else "ok" if r["steps_per_s"] >= r["target"] else "BELOW"
        )
        target = "-" if r["target"] is None else f"{r['target']:.0f}"
        print(
            f"{label:34s} {r['steps']:10d} {r['seconds']:9.3f} {r['steps_per_s']:12.0f} "
            f"{r['sim_per_wall']:12.2f} {target:>9s} {verdict}"
        )
    return rows
