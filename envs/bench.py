"""Env throughput: `bench_env(args)` (the `env` section of `jaxphal bench`).

Per task (PhalangeTrack, FingerTrack), three ways of stepping it with uniform random
activations near the start equilibrium, compile excluded, best of `args.repeats`
rounds:
- one Gymnasium env (`gymnasium.make`, Python loop, one jitted step per call), and
  the same at the peer's 20 ms control interval (`PEER_DT`; the substeps and Jacobians
  per interval scaled with it, so each substep is the default's);
- a 64-env vector env (`gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`);
- the JAX-native env, 256 envs (`vmap`) inside one `lax.scan`.
Reported in env steps per second and simulated seconds per wall second, with the time
from `gymnasium.make` to the first step (from the compile cache when it holds the
programs). With `args.peer_python`, the interpreter of a venv holding MyoSuite, each
round also times MyoSuite's finger env (`_peer_myosuite.py`, `PEER`) in that
interpreter, and the table ends with the issue's ratios in simulated time.
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import jax
import numpy as np

from jaxphal._cli import EXIT_FAILED, CLIError

from . import IDS
from ._gym import ENVS

LABELS = (
    "gymnasium, 1 env",
    "gymnasium vector, 64 envs",
    "JAX-native, 256 envs in lax.scan",
    "gymnasium, 1 env, 20 ms control",
)
# Env steps/s the phalange must reach (none set for the finger yet).
TARGETS = {"PhalangeTrack": dict(zip(LABELS[:3], (200.0, 5_000.0, 10_000.0), strict=True))}
# Steps per round: one env, vector env (x 64), JAX-native (x 256): the finger's cost
# ~20x more a step (a Jacobian per millisecond of its 81-state plant).
SIZES = {"PhalangeTrack": (200, 50, 100), "FingerTrack": (50, 5, 5)}
# The peer: MyoSuite 3's finger reach (5 MTUs, 4 hinges, 20 ms control), stepped 500
# times alone and 20 times as 64 synchronous envs (and as many asynchronous ones as cores).
PEER = ("myoFingerReachRandom-v0", 500, 20)
PEER_DT = 0.02  # [s] MyoSuite's finger envs' control interval
# In simulated seconds per wall second: jaxphal's one env against MyoSuite's one env, and
# the JAX-native batch against MyoSuite's best vector env, at least.
PEER_TARGETS = {"one env": 1.0, "batch": 5.0}


def bench_env(args, tasks=("PhalangeTrack", "FingerTrack")) -> dict:
    peer = getattr(args, "peer_python", None)
    return {task: _bench_task(task, getattr(args, "repeats", 3), peer) for task in tasks}


def _peer_round(python: str) -> dict:
    """One round of `_peer_myosuite.py` in `python`: the JSON it prints."""
    script = Path(__file__).with_name("_peer_myosuite.py")
    env_id, steps, vec_steps = PEER
    done = subprocess.run(
        [python, str(script), env_id, str(steps), str(vec_steps)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise CLIError(f"--peer-python: {script.name} failed in {python}: {tail}", EXIT_FAILED)
    return json.loads(done.stdout.strip().splitlines()[-1])


def _bench_task(task: str, repeats: int, peer: str | None = None) -> dict:
    rng = np.random.default_rng(0)
    n1, n2, n3 = SIZES[task]
    fenv = ENVS[task]()
    params = fenv.default_params
    a0 = 2.0 * np.asarray(params.a0) - 1.0  # the start activations as Gymnasium actions

    def near_start(*shape):
        return np.clip(a0 + rng.uniform(-0.1, 0.1, (*shape, fenv.num_actions)), -1.0, 1.0)

    ready = {}
    acts = near_start(n1)

    def single(label, **options):
        t = time.perf_counter()
        env = gym.make(IDS[task], **options)
        env.reset(seed=0)
        env.step(acts[0])
        ready[label] = time.perf_counter() - t

        def run():
            for a in acts:
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()

        return env, run

    dt = float(params.dt)
    env, run_single = single(LABELS[0])
    coarse = ENVS[task].at_interval(PEER_DT)  # the same substeps, more per interval
    env_coarse, run_coarse = single(LABELS[3], dt=PEER_DT, n_sub=coarse.n_sub, n_jac=coarse.n_jac)

    t = time.perf_counter()
    venv = gym.make_vec(IDS[task], num_envs=64, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    vacts = near_start(n2, 64)
    venv.step(vacts[0])
    ready[LABELS[1]] = time.perf_counter() - t

    def vector():
        for a in vacts:
            venv.step(a)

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
    t = time.perf_counter()
    jax.block_until_ready(run(key))
    ready[LABELS[2]] = time.perf_counter() - t

    fns = {
        LABELS[0]: (n1, run_single),
        LABELS[1]: (n2 * 64, vector),
        LABELS[2]: (n_envs * n3, lambda: jax.block_until_ready(run(key))),
        LABELS[3]: (n1, run_coarse),
    }
    seconds = {label: [] for label in fns}
    peers = []
    for _ in range(repeats):  # rounds: the peer, then each of ours once
        if peer:
            peers.append(_peer_round(peer))
        for label, (_, fn) in fns.items():
            t = time.perf_counter()
            fn()
            seconds[label].append(time.perf_counter() - t)
    for e in (env, venv, env_coarse):
        e.close()

    rows = {}
    for label, (steps, _) in fns.items():
        r = rows[label] = {"steps": steps, "seconds": min(seconds[label])}
        r["ready_s"] = ready[label]
        r["steps_per_s"] = steps / r["seconds"]
        r["sim_per_wall"] = r["steps_per_s"] * (PEER_DT if label == LABELS[3] else dt)
        r["target"] = TARGETS.get(task, {}).get(label)
    print(
        f"\n== env: {task}, random activations within 0.05 of the start's, dt = "
        f"{dt * 1e3:g} ms, best of {repeats} rounds"
    )
    print(
        f"{'':40s} {'env steps':>10s} {'seconds':>9s} {'env-steps/s':>12s} "
        f"{'sim s/wall s':>12s} {'to 1st step':>11s} {'target':>9s}"
    )
    for label, r in rows.items():
        verdict = (
            "" if r["target"] is None else "ok" if r["steps_per_s"] >= r["target"] else "BELOW"
        )
        target = "-" if r["target"] is None else f"{r['target']:.0f}"
        print(
            f"{label:40s} {r['steps']:10d} {r['seconds']:9.3f} {r['steps_per_s']:12.0f} "
            f"{r['sim_per_wall']:12.2f} {r['ready_s']:10.1f}s {target:>9s} {verdict}"
        )
    if peers:
        rows["peer"] = _peer_rows(peers, rows)
    return rows


def _peer_rows(peers: list[dict], ours: dict) -> dict:
    """MyoSuite's rows (best over the rounds) and the ratios against `PEER_TARGETS`."""
    dt = peers[0]["dt"]
    rows = {}
    for kind, label in (("single", "1 env"), ("sync", "sync vector, 64 envs")):
        best = min(p[kind]["seconds"] for p in peers)
        rows[label] = {"steps": peers[0][kind]["steps"], "seconds": best}
    n = peers[0]["async"]["num_envs"]
    best = min(p["async"]["seconds"] for p in peers)
    rows[f"async vector, {n} envs"] = {"steps": peers[0]["async"]["steps"], "seconds": best}
    for label, r in rows.items():
        r["steps_per_s"] = r["steps"] / r["seconds"]
        r["sim_per_wall"] = r["steps_per_s"] * dt
        print(
            f"{'MyoSuite ' + label:40s} {r['steps']:10d} {r['seconds']:9.3f} "
            f"{r['steps_per_s']:12.0f} {r['sim_per_wall']:12.2f}"
            + (f" {min(p['ready_s'] for p in peers):10.1f}s" if label == "1 env" else "")
        )
    vec = max(r["sim_per_wall"] for label, r in rows.items() if "vector" in label)
    one = rows["1 env"]["sim_per_wall"]
    ratios = {
        "one env": ours[LABELS[0]]["sim_per_wall"] / one,
        "one env, 20 ms control": ours[LABELS[3]]["sim_per_wall"] / one,
        "batch": ours[LABELS[2]]["sim_per_wall"] / vec,
    }
    print(
        f"in simulated time, against {PEER[0]} (MyoSuite {peers[0]['versions']['myosuite']}): "
        f"one env {ratios['one env']:.2f}x at jaxphal's control interval, "
        f"{ratios['one env, 20 ms control']:.2f}x at MyoSuite's {PEER_DT * 1e3:g} ms "
        f"(target >= {PEER_TARGETS['one env']:g}x), "
        f"JAX-native batch vs MyoSuite's best vector env {ratios['batch']:.2f}x "
        f"(target >= {PEER_TARGETS['batch']:g}x)"
    )
    return {"env": PEER[0], "dt": dt, "rows": rows, "ratios": ratios, "rounds": peers}
