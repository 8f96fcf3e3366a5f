"""PPO on the JAX-native phalange envs (equinox + optax, one jitted iteration).

    jaxphal train --env PhalangeTrack --out runs/track

Each iteration steps `--num-envs` environments for `--rollout` control intervals
inside one `lax.scan` (the functional env's auto-reset), computes GAE advantages
(truncated episodes bootstrap from `info["final_observation"]`, terminated ones do
not), and takes `--epochs` x `--minibatches` clipped-PPO steps (the actor's and the
critic's gradients each clipped to `max_grad_norm`, then optax: clip_by_global_norm and
adam with a linearly decaying learning rate). Writes into
--out: checkpoint.eqx/.json and optimizer.eqx (every --checkpoint-every iterations and
at the end, each atomically; --resume continues from them with the same settings: the
weights, optimiser state and iteration count are restored, the episodes restart),
metrics.csv, learning_curve.png and eval.json (the agent next to the PD CNS, zero,
random and pre-tension policies on fixed seeds). `stop_at` (`--stop-at`) ends a run
early, after the iteration that reaches that many env steps, as if it ended there
(checkpoint, scoring, evaluation), while the learning rate keeps the schedule of
`total_steps`: a run is stopped at a budget, and `--resume` with a later `--stop-at`
takes it further.

PPO's return has setbacks (an exploratory episode that terminates), so every
`select_every` iterations the mean-action policy is scored on `select_episodes` fixed
episodes (seed + 1, not the final evaluation's seed 0) and the best so far is kept in
best.eqx/.json; the final evaluation scores that one.

`init` starts a run from another run's checkpoint instead of a fresh network (a warm
start: its weights, log std and observation normaliser; a fresh optimiser and
learning-rate schedule), for a task with the same observation and action sizes, e.g.
FingerTrack from FingerPose.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import optax

from jaxphal import envs
from jaxphal.envs import policies
from jaxphal.files import clear_outputs, csv_text, write_atomic, write_json

from . import _agent

_COST = ("wall_s", "env_steps")  # a run's training cost, in its history
_COUNTS = ("total_steps", "num_envs", "rollout", "epochs", "minibatches", "hidden")
_PPO_RULES = {  # PPOConfig field: (test, rule)
    **dict.fromkeys((*_COUNTS, "select_episodes"), (lambda v: v >= 1, ">= 1")),
    "select_every": (lambda v: v >= 0, ">= 0 (0: keep the last)"),
    "gamma": (lambda v: 0 < v < 1, "in (0, 1)"),
    "gae_lambda": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    **dict.fromkeys(("clip", "lr", "max_grad_norm", "reward_scale"), (lambda v: v > 0, "> 0")),
    **dict.fromkeys(("vf_coef", "ent_coef"), (lambda v: v >= 0, ">= 0")),
    "seed": (lambda v: 0 <= v < 2**32, "in [0, 2**32)"),
}


def check_fields(cfg, fields) -> None:
    """One-line ValueErrors naming the field of `cfg` (a training config with an `env`)
    that breaks its rule in `_PPO_RULES`, as the config's checks do."""
    if cfg.env not in envs.ENVS:
        raise ValueError(f"env: expected one of {', '.join(sorted(envs.ENVS))}, got {cfg.env!r}")
    for field in fields:
        ok, rule = _PPO_RULES[field]
        value = getattr(cfg, field)
        if not (math.isfinite(value) and ok(value)):
            raise ValueError(f"{field}: must be {rule}, got {value!r}")


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    env: str = "PhalangeTrack"
    total_steps: int = 3_000_000  # env steps (control intervals, all envs together)
    num_envs: int = 128
    rollout: int = 32
    epochs: int = 4
    minibatches: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    vf_coef: float = 0.5
    ent_coef: float = 0.0
    lr: float = 3e-4
    max_grad_norm: float = 0.5
    reward_scale: float = 10.0  # rewards x reward_scale / (10 dt): O(1) per step
    anneal_lr: bool = True  # linear decay of the learning rate to 0
    hidden: int = 128
    seed: int = 0
    select_every: int = 25  # iterations between scorings for best.eqx (0: keep the last)
    select_episodes: int = 16
    dt: float | None = None  # [s] control interval (`PhalangeEnv.at_interval`); None: 10 ms
    init: str | None = None  # a checkpoint whose weights and normaliser start the run

    def __post_init__(self):
        check_fields(self, _PPO_RULES)
        if self.dt is not None:
            envs.ENVS[self.env].at_interval(self.dt)  # a ValueError naming dt
            if self.dt == envs.ENVS[self.env].default_dt():  # the default, one way to say it
                object.__setattr__(self, "dt", None)
        batch = self.num_envs * self.rollout
        if self.total_steps < batch:
            raise ValueError(
                f"total_steps: must be >= num_envs x rollout = {batch}, got {self.total_steps}"
            )
        if batch % self.minibatches:
            raise ValueError(
                f"num_envs x rollout: must be divisible by minibatches = {self.minibatches}, "
                f"got {self.num_envs} x {self.rollout}"
            )

    @property
    def iterations(self) -> int:
        return self.total_steps // (self.num_envs * self.rollout)


# What `train` writes into its output directory.
OUTPUTS = (
    "checkpoint.eqx",
    "checkpoint.json",
    "optimizer.eqx",
    "best.eqx",
    "best.json",
    "metrics.csv",
    "learning_curve.png",
    "eval.json",
)


class Carry(eqx.Module):
    obs: jax.Array
    state: envs.EnvState
    ep_return: jax.Array  # running (unscaled) return of each env's episode


def make(cfg: PPOConfig, env=None, params=None):
    """(init, iteration) for `cfg`: init(key) -> (model, opt_state, carry);
    iteration(model, opt_state, carry, key) -> (..., stats), jitted."""
    env, params = interval_env(cfg.env, cfg.dt, env, params)
    acfg = _agent.AgentConfig(obs_size=env.obs_size, num_actions=env.num_actions, hidden=cfg.hidden)
    opt = optimiser(cfg)
    scale = cfg.reward_scale / (10.0 * params.dt)
    batch = cfg.num_envs * cfg.rollout
    mb = batch // cfg.minibatches

    def init(key):
        k_model, k_env = jax.random.split(key)
        model = _agent.ActorCritic(acfg, k_model)
        obs, state = jax.vmap(env.reset, (0, None))(jax.random.split(k_env, cfg.num_envs), params)
        model = eqx.tree_at(lambda m: m.norm, model, model.norm.update(obs))
        opt_state = opt.init(eqx.filter(model, eqx.is_inexact_array))
        return model, opt_state, Carry(obs, state, jnp.zeros(cfg.num_envs))

    def rollout(model, carry: Carry, key):
        def body(c: Carry, k):
            k_act, k_env = jax.random.split(k)
            mean, value, log_std = jax.vmap(model)(c.obs)
            raw = mean + jnp.exp(log_std) * jax.random.normal(k_act, mean.shape, mean.dtype)
            logp = _agent.log_prob(mean, log_std, raw)
            action = jnp.clip(raw.astype(jnp.float64), 0.0, 1.0)
            obs, state, reward, term, trunc, info = jax.vmap(env.step, (0, 0, 0, None))(
                jax.random.split(k_env, cfg.num_envs), c.state, action, params
            )
            final_value = jax.vmap(model)(info["final_observation"])[1].astype(jnp.float64)
            value = value.astype(jnp.float64)
            ep_return = c.ep_return + reward
            done = term | trunc
            out = dict(
                obs=c.obs,
                raw=raw,
                logp=logp,
                value=value,
                reward=scale * discounted_reward(env, params, cfg.gamma, reward, term, info),
                term=term,
                done=done,
                final_value=final_value,
                finished=jnp.where(done, ep_return, jnp.nan),
                error=info["tip_error_mm"],
            )
            return Carry(obs, state, jnp.where(done, 0.0, ep_return)), out

        return jax.lax.scan(body, carry, jax.random.split(key, cfg.rollout))

    def advantages(traj, last_value):
        # Bootstrap: next value is the next obs's, or the final obs's when truncated,
        # or 0 when terminated.
        next_value = jnp.concatenate([traj["value"][1:], last_value[None]])
        next_value = jnp.where(
            traj["done"], jnp.where(traj["term"], 0.0, traj["final_value"]), next_value
        )
        delta = traj["reward"] + cfg.gamma * next_value - traj["value"]

        def back(gae, x):
            d, done = x
            gae = d + cfg.gamma * cfg.gae_lambda * jnp.where(done, 0.0, gae)
            return gae, gae

        _, adv = jax.lax.scan(back, jnp.zeros_like(last_value), (delta, traj["done"]), reverse=True)
        return adv, adv + traj["value"]

    def loss_fn(model, b):
        mean, value, log_std = jax.vmap(model)(b["obs"])
        logp = _agent.log_prob(mean, log_std, b["raw"])
        ratio = jnp.exp(logp - b["logp"])
        adv = (b["adv"] - b["adv"].mean()) / (b["adv"].std() + 1e-8)
        pg = -jnp.mean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip, 1 + cfg.clip) * adv))
        vf = 0.5 * jnp.mean((value - b["ret"]) ** 2)
        entropy = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        return pg + cfg.vf_coef * vf - cfg.ent_coef * entropy, (pg, vf)

    @eqx.filter_jit
    def iteration(model, opt_state, carry, key):
        k_roll, k_perm = jax.random.split(key)
        carry, traj = rollout(model, carry, k_roll)
        last_value = jax.vmap(model)(carry.obs)[1].astype(jnp.float64)
        adv, ret = advantages(traj, last_value)
        flat = {
            k: v.reshape(batch, *v.shape[2:])
            for k, v in dict(
                obs=traj["obs"], raw=traj["raw"], logp=traj["logp"], adv=adv, ret=ret
            ).items()
        }
        flat = jax.tree_util.tree_map(
            lambda x: x.astype(_agent.DTYPE) if x.dtype == jnp.float64 else x, flat
        )

        dynamic, static = eqx.partition(model, eqx.is_array)

        def epoch(c, k):
            perm = jax.random.permutation(k, batch)

            def minibatch(c, idx):
                d, o = c
                m = eqx.combine(d, static)
                b = {key_: v[idx] for key_, v in flat.items()}
                (loss, (pg, vf)), grads = eqx.filter_value_and_grad(loss_fn, has_aux=True)(m, b)
                grads = eqx.tree_at(
                    lambda g: g.norm,
                    grads,
                    replace_fn=lambda n: jax.tree_util.tree_map(jnp.zeros_like, n),
                )
                grads = eqx.tree_at(
                    lambda g: (g.actor, g.critic),
                    grads,
                    (_clip(grads.actor, cfg.max_grad_norm), _clip(grads.critic, cfg.max_grad_norm)),
                )
                updates, o = opt.update(grads, o, eqx.filter(m, eqx.is_inexact_array))
                return (eqx.filter(eqx.apply_updates(m, updates), eqx.is_array), o), (pg, vf)

            return jax.lax.scan(minibatch, c, perm.reshape(cfg.minibatches, mb))

        (dynamic, opt_state), (pg, vf) = jax.lax.scan(
            epoch, (dynamic, opt_state), jax.random.split(k_perm, cfg.epochs)
        )
        model = eqx.combine(dynamic, static)
        # Update the observation normaliser after the gradient steps (frozen in them).
        model = eqx.tree_at(
            lambda m: m.norm, model, model.norm.update(flat["obs"].astype(jnp.float64))
        )
        finished = traj["finished"]
        stats = dict(
            episodes=jnp.sum(jnp.isfinite(finished)),
            return_sum=jnp.nansum(finished),
            terminated=jnp.sum(traj["term"]),
            tip_error_mm=jnp.nanmean(traj["error"]),
            pg_loss=pg.mean(),
            vf_loss=vf.mean(),
            std=jnp.exp(model.log_std).mean(),
        )
        return model, opt_state, carry, stats

    return env, params, acfg, init, iteration


def train(
    cfg: PPOConfig,
    out: Path,
    *,
    resume=False,
    checkpoint_every=50,
    progress=True,
    eval_episodes=16,
    stop_at: int | None = None,
) -> dict:
    """Run PPO for `cfg` (to `stop_at` env steps, when given); returns the metrics history,
    the final model and the best one (`best`, the last when `select_every` is 0), and
    with `eval_episodes` the best's evaluation (`eval`)."""
    if not checkpoint_every >= 1:
        raise ValueError(f"checkpoint_every: must be >= 1 iteration, got {checkpoint_every!r}")
    batch = cfg.num_envs * cfg.rollout
    if stop_at is not None and not batch <= stop_at <= cfg.total_steps:
        raise ValueError(
            f"stop_at: must be in [num_envs x rollout, total_steps] = [{batch}, "
            f"{cfg.total_steps}] env steps, got {stop_at!r}"
        )
    last = cfg.iterations if stop_at is None else min(-(-stop_at // batch), cfg.iterations)
    if not eval_episodes >= 0:
        raise ValueError(f"eval_episodes: must be >= 0, got {eval_episodes!r}")
    from tqdm.auto import tqdm

    env, params, acfg, init, iteration = make(cfg)
    warm = None if resume or cfg.init is None else warm_start(cfg.init, acfg)
    key = jax.random.PRNGKey(cfg.seed)
    k_init, key = jax.random.split(key)
    model, opt_state, carry = init(k_init)
    init_cost = {}  # the warm start's training, which the run's cost includes
    if warm is not None:
        model, init_cost = warm
    history, start = [], 0
    ckpt, best_path = out / "checkpoint.eqx", out / "best.eqx"
    best_return = -float("inf")
    select_key = jax.random.PRNGKey(cfg.seed + 1)
    score = eqx.filter_jit(
        lambda m: jnp.mean(
            policies.rollout(env, _agent.as_policy(m), params, select_key, cfg.select_episodes)[
                "return"
            ]
        )
    )
    if not resume:  # a new run: nothing of an earlier one may survive in `out`
        clear_outputs(out, OUTPUTS)
    if resume:
        if not ckpt.exists():
            raise FileNotFoundError(f"{ckpt}: no checkpoint to resume from")
        model, meta = _agent.load(ckpt)
        defaults = {f.name: f.default for f in dataclasses.fields(PPOConfig)}
        if {**defaults, **meta["ppo"]} != dataclasses.asdict(cfg):  # fields added since
            raise ValueError(f"{ckpt}: trained with different settings; resume with the same ones")
        opt_state = _agent.load_tree(out / "optimizer.eqx", opt_state)
        start, history = meta["iteration"], meta["history"]
        init_cost = meta.get("init_cost", {})
    best = model  # until a scoring beats -inf (or best.eqx of the resumed run)
    if resume and best_path.exists():
        best, best_meta = _agent.load(best_path)
        best_return = best_meta["select_return"]
    t0 = time.perf_counter()
    bar = tqdm(
        range(start, last),
        initial=start,
        total=last,
        disable=not progress,
        unit="it",
        desc=cfg.env,
    )

    def meta(i):
        return {
            "ppo": dataclasses.asdict(cfg),
            "agent": dataclasses.asdict(acfg),
            "iteration": i,
            "history": history,
            **({"init_cost": init_cost} if init_cost else {}),
        }

    offset = history[-1]["wall_s"] if history and start else 0.0  # time before a resume
    for i in bar:
        model, opt_state, carry, stats = iteration(
            model, opt_state, carry, jax.random.fold_in(key, i)
        )
        s = {k: float(v) for k, v in stats.items()}
        row = {
            "iteration": i + 1,
            "env_steps": (i + 1) * cfg.num_envs * cfg.rollout,
            "wall_s": time.perf_counter() - t0 + offset,
            "episode_return": s["return_sum"] / s["episodes"] if s["episodes"] else float("nan"),
            **{
                k: s[k]
                for k in ("episodes", "terminated", "tip_error_mm", "pg_loss", "vf_loss", "std")
            },
        }
        row["select_return"] = float("nan")
        scoring = cfg.select_every and ((i + 1) % cfg.select_every == 0 or i + 1 == last)
        if scoring:
            row["select_return"] = float(score(model))
        history.append(row)  # before best.json is written, so its history ends at its row
        if scoring and row["select_return"] > best_return:
            best, best_return = model, row["select_return"]
            _agent.save(best_path, model, {**meta(i + 1), "select_return": best_return})
        bar.set_postfix(ret=f"{row['episode_return']:.2f}", err=f"{row['tip_error_mm']:.2f}mm")
        if (i + 1) % checkpoint_every == 0 or i + 1 == last:
            _agent.save_tree(out / "optimizer.eqx", opt_state)
            _agent.save(ckpt, model, meta(i + 1))
    bar.close()
    _write_metrics(out, history)
    from .evaluate import evaluate, learning_curve, print_table

    if not cfg.select_every:  # best.eqx is the last model
        best = model
        _agent.save(best_path, model, {**meta(last), "select_return": float("nan")})
    result = {"history": history, "model": model, "best": best}
    baselines = {}
    if eval_episodes > 0:
        cost = {k: [v] for k, v in run_cost(meta(last)).items()}
        rows = evaluate(
            env, params, {"ppo": _agent.as_policy(best)}, eval_episodes, training={"ppo": cost}
        )
        print_table(rows, f"{cfg.env}: {eval_episodes} episodes, seed 0")
        write_json(out / "eval.json", rows)
        result["eval"] = rows
        baselines = {k: v["return_mean"] for k, v in rows.items() if k != "ppo"}
    learning_curve(
        history, out / "learning_curve.png", title=f"PPO on {cfg.env}", baselines=baselines
    )
    return result


def warm_start(path: str, acfg: _agent.AgentConfig) -> tuple[_agent.ActorCritic, dict]:
    """The model of checkpoint `path` (weights, log std and observation normaliser) to
    start a run from, e.g. FingerTrack from FingerPose, and what training it cost
    ({"wall_s", "env_steps"}: its whole run, from the checkpoint.json beside it when
    there is one, and that run's own warm start). Its agent must be `acfg` (the same
    observation and action sizes and hidden width). ValueErrors name `init`."""
    try:
        model, meta = _agent.load(path)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"init: {path}: not a checkpoint of jaxphal train ({e})") from None
    want = dataclasses.asdict(acfg)
    if diff := {k: v for k, v in meta["agent"].items() if want.get(k) != v}:
        got = ", ".join(f"{k} {v} (this run: {want.get(k)})" for k, v in diff.items())
        raise ValueError(f"init: {path}: its agent has {got}")
    run = Path(path).with_name("checkpoint.json")
    try:
        return model, run_cost(json.loads(run.read_text()) if run.is_file() else meta)
    except (ValueError, KeyError, IndexError) as e:
        raise ValueError(f"init: {path}: no training history ({e!r})") from None


def run_cost(meta: dict) -> dict:
    """{"wall_s", "env_steps"} a run's checkpoint metadata says its training cost: its
    history to its last row, and the training of the run it was warm-started from."""
    return {k: meta["history"][-1][k] + meta.get("init_cost", {}).get(k, 0) for k in _COST}


def interval_env(task: str, dt: float | None, env=None, params=None):
    """(env, params) of `task` at the control interval `dt` [s] (None: the default),
    each made only where not given."""
    if env is None:
        env = envs.ENVS[task]() if dt is None else envs.ENVS[task].at_interval(dt)
    if params is None:
        params = env.default_params if dt is None else env.make_params(dt=dt)
    return env, params


def discounted_reward(env, params, gamma: float, reward, terminated, info):
    """The env's reward with a terminated step's charge for the horizon left replaced by
    its discounted value, the termination rate summed with discount over the steps left:
    what PPO's discounted return would have charged the worst continuation, so
    terminating never scores better in what PPO optimises either. Bounded by
    rate dt / (1 - gamma), where the env's undiscounted charge can reach thousands."""
    left = jnp.maximum(jnp.round((params.horizon - info["t"]) / params.dt), 0.0)
    worst = env.termination_rate(params) * params.dt * (1.0 - gamma ** (left + 1)) / (1.0 - gamma)
    return jnp.where(terminated, -worst, reward)


def _clip(grads, max_norm: float):
    """`grads` scaled to a global norm of at most `max_norm`. The actor and the critic are
    clipped each on its own before the optimiser's global clip: with one norm, which the
    critic's gradients (value errors of 1e3-1e4 after termination penalties) presumably
    dominate, seed 0 collapsed on both tasks; with the separate clips Track seeds 0-2 and
    Reach seed 0 learn (README)."""
    norm = optax.global_norm(grads)
    return jax.tree_util.tree_map(lambda g: g * jnp.minimum(1.0, max_norm / (norm + 1e-6)), grads)


def optimiser(cfg: PPOConfig):
    """clip_by_global_norm, then Adam with a learning rate decaying linearly to 0 over
    the run (per minibatch step) when `anneal_lr`."""
    steps = cfg.iterations * cfg.epochs * cfg.minibatches
    lr = optax.linear_schedule(cfg.lr, 0.0, steps) if cfg.anneal_lr else cfg.lr
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(lr))


def _write_metrics(out: Path, history) -> None:
    if history:
        cols = list(history[0])
        write_atomic(out / "metrics.csv", csv_text(cols, [[r[c] for c in cols] for r in history]))
