"""Baseline policies for the functional envs, and a batched rollout to score them.

A policy is an equinox module with two pure methods (`Policy`; gymnax/optax style):

    pstate = policy.init(params)
    action, pstate = policy.act(key, pstate, obs, env_state, params)

`pd_cns(...)` is the paper's virtual CNS (docs/model.md Secs. 4, 6 and 11): a virtual
phalange or finger, identical to the real one, driven along the planned path (the
phalange at its tip, the finger at its joints), and one PD muscle-tendon controller per
MTU, F_CF,i = max(0, K_P eps_i + R_D eps_i' + F_PT) with eps_i = (real - virtual)
tendon length (eq. 17; the integral of eps_i' from equal lengths). It reads the real
tendon lengths and rates (what the observation scales), and the plan from the env
state (the CNS knows what it intends). On a drawn plant (`EnvParams.randomise`) its
virtual phalange keeps the nominal physics, and it subtracts the start's difference
between the drawn and the nominal tendon lengths (a CNS calibrated to its body's rest
lengths, not to its masses or tendons). The paper's gains need a control
interval of 1 ms or less: K_P = 6.7e3 N/m closes a loop of ~500 rad/s through the free
joint, which a 10 ms zero-order hold destabilises (see the README).
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxphal import plant as phys

from . import _env
from . import _finger_tasks as finger_tasks
from . import _tasks as tasks


class Policy(eqx.Module):
    """A policy: `init(params)` its state at an episode's start, `act(key, pstate, obs,
    env_state, params)` the activations in [0, 1]^n and the next state. An equinox
    module, so its arrays (gains, network weights) are traced: `rollout` compiles once
    per kind of policy and env, not once per call."""

    name: ClassVar[str] = "policy"

    def init(self, params):
        return ()

    @abc.abstractmethod
    def act(self, key, ps, obs, s, params) -> tuple[jax.Array, Any]:
        raise NotImplementedError


class _Zero(Policy):
    name = "zero"

    def act(self, key, ps, obs, s, params):
        return jnp.zeros(params.physics.n_mtu), ps


class _Random(Policy):
    name = "random"

    def act(self, key, ps, obs, s, params):
        return jax.random.uniform(key, (params.physics.n_mtu,), dtype=jnp.float64), ps


class _Pretension(Policy):
    name = "pretension"

    def act(self, key, ps, obs, s, params):
        return params.a0, ps


def zero() -> Policy:
    """No activation at all (a = 0: every MTU relaxes)."""
    return _Zero()


def random_uniform() -> Policy:
    """a ~ U[0, 1]^n, a fresh draw every control interval."""
    return _Random()


def pretension() -> Policy:
    """Hold the activations of the start equilibrium (`EnvParams.a0`: the pre-tension
    F_PT on every MTU of the phalange; on the finger, what holds it straight)."""
    return _Pretension()


class CNSState(NamedTuple):
    virtual: phys.VirtualPhalange
    t: jax.Array  # [s]


def _command(task, t, physics):
    """The planned tip velocity [m/s] of a phalange task, or joint rates [rad/s] (N, 3)
    of a finger task: what the virtual chain's drives follow."""
    if isinstance(task, finger_tasks.FingerTask):
        return finger_tasks.plan(task, t)[1]
    return tasks.plan(task, t, physics.phalange.length, projected=True)[1]


class _PDCNS(Policy):
    kp: Any
    rd: Any
    n_sub: int = eqx.field(static=True)
    name = "pd_cns"

    def init(self, params):
        return CNSState(phys.rest_virtual(params.physics), jnp.zeros(()))

    def act(self, key, ps: CNSState, obs, s: _env.EnvState, params):
        ph = params.physics
        fresh = self.init(params)  # a new episode (also after an auto-reset)
        ps = jax.tree_util.tree_map(lambda a, b: jnp.where(s.steps == 0, a, b), fresh, ps)
        ctl = ph.controller
        k_p = ctl.kp if self.kp is None else self.kp
        r_d = ctl.rd if self.rd is None else self.rd
        r = phys.readout(s.plant, _env.plant_physics(s, params))  # the real tendons
        # Calibrated at the start: a drawn plant's tendons (EnvParams.randomise) start
        # longer or shorter than the nominal ones by this much (zero for the nominal).
        offset = s.rest_length - phys.readout(params.plant0, ph).length
        v_len, v_rate = phys.virtual_tendons(ps.virtual, ph)
        eps = r.length - offset - v_len
        f_cf = k_p * eps + r_d * (r.length_rate - v_rate) + ctl.pretension
        f_cf = jnp.maximum(f_cf, 0.0)
        cmd = lambda t: _command(s.task, t, ph)  # noqa: E731
        virtual = phys.advance_virtual(ps.virtual, cmd, ps.t, ph, params.dt, self.n_sub)
        return f_cf / params.f_max, CNSState(virtual, ps.t + params.dt)


def pd_cns(kp=None, rd=None, n_sub: int = 1) -> Policy:
    """The paper's virtual CNS as a policy. Gains K_P [N/m], R_D [N s/m] (scalars or one
    per MTU) default to `params.physics.controller`; the virtual chain is advanced with
    ROS2 (`n_sub` substeps per control interval) along the task's plan."""
    as_array = lambda g: None if g is None else jnp.asarray(g, jnp.float64)  # noqa: E731
    return _PDCNS(as_array(kp), as_array(rd), n_sub)


BASELINES = {"pd_cns": pd_cns, "zero": zero, "random": random_uniform, "pretension": pretension}


def rollout(env, policy: Policy, params, key, num_envs: int, num_steps: int | None = None):
    """Run `num_envs` episodes (one per key split) for `num_steps` control intervals
    (default: one horizon) with `step_env` (no auto-reset; a finished episode's later
    steps are masked out). Returns dict of arrays: per-env `return`, `length`,
    `terminated`, `reason`, the mean over the steps before a termination of every error
    the env's info reports (`mean_tip_error_mm`, for a finger task also
    `mean_posture_error_deg`), and the per-step `tip` and `desired` tip of env 0."""
    if num_steps is None:
        num_steps = int(round(float(params.horizon) / float(params.dt)))
    res = _rollout(env, policy, params, jax.random.split(key, num_envs), num_steps)
    res["tip"], res["desired"] = res["tip"][0], res["desired"][0]
    return res


@eqx.filter_jit
def _rollout(env, policy: Policy, params, keys, num_steps: int):
    def one(key):
        k_reset, k_run = jax.random.split(key)
        obs, s = env.reset(k_reset, params)
        ps = policy.init(params)

        def body(carry, k):
            obs, s, ps, done = carry
            ka, ks = jax.random.split(k)
            a, ps = policy.act(ka, ps, obs, s, params)
            obs2, s2, r, te, tr, info = env.step_env(ks, s, a, params)
            live = ~done
            out = dict(
                reward=jnp.where(live, r, 0.0),
                live=live,
                terminated=te & live,
                reason=jnp.where(live, info["termination_reason"], 0),
                err={k: jnp.where(live & ~te, info[k], 0.0) for k in _errors(info)},
                tip=phys.readout(s2.plant, _env.plant_physics(s2, params)).tip,
                desired=env.desired_tip(s2.task, s2.t, params),
            )
            return (obs2, s2, ps, done | te | tr), out

        _, out = jax.lax.scan(
            body, (obs, s, ps, jnp.zeros((), bool)), jax.random.split(k_run, num_steps)
        )
        n_ok = jnp.sum(out["live"] & ~out["terminated"])
        return dict(
            **{"return": jnp.sum(out["reward"])},
            length=jnp.sum(out["live"]),
            terminated=jnp.any(out["terminated"]),
            reason=jnp.max(out["reason"]),
            **{f"mean_{k}": jnp.sum(e) / jnp.maximum(n_ok, 1) for k, e in out["err"].items()},
            tip=out["tip"],
            desired=out["desired"],
        )

    return jax.vmap(one)(keys)


def _errors(info) -> list[str]:
    """The error entries of a step's info (`tip_error_mm`, `posture_error_deg`, ...)."""
    return [k for k in info if k.endswith(("_mm", "_deg"))]
