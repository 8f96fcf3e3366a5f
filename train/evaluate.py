"""Score trained agents next to the baselines on fixed episodes, with bootstrap intervals.

    jaxphal evaluate --checkpoint runs/track-s*/best.eqx --episodes 64

Every policy runs the same episodes (the same reset keys, so the same tasks) of the
checkpoints' env with its default params at the checkpoints' control interval
(`PPOConfig.dt`): the trained PPO agents (mean action; one per
training seed), the paper's PD CNS (`envs.policies.pd_cns`, gains of the env's physics
config), zero, uniform random, and holding the pre-tension. For each policy: the mean
return and error (over seeds and episodes) with a 95 % stratified bootstrap interval
(training seeds resampled, then the episodes of each drawn seed), the fraction of
episodes terminated, and for trained agents their training wall time and env steps.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxphal.envs import policies
from jaxphal.files import write_atomic

LEVEL = 0.95


def scores(env, params, agents: dict, episodes: int, seed: int = 0, baselines=()) -> dict:
    """{policy: {"return", "terminated", <error>: array (seeds, episodes)}}: every policy of
    `agents` ({name: [Policy per training seed]}) and of `baselines` (names in
    `policies.BASELINES`, one "seed" each) on the same `episodes` fixed episodes; the
    errors are the env's (`tip_error_mm`, on a finger task also `posture_error_deg`),
    means over the steps before any termination."""
    pols = {name: list(ps) for name, ps in agents.items()}
    pols.update({name: [policies.BASELINES[name]()] for name in baselines})
    key = jax.random.PRNGKey(seed)
    out = {}
    for name, members in pols.items():
        runs = [policies.rollout(env, pol, params, key, episodes) for pol in members]
        keys = ["return", "terminated"] + [k[5:] for k in runs[0] if k.startswith("mean_")]
        src = {k: ("mean_" + k if "mean_" + k in runs[0] else k) for k in keys}
        out[name] = {k: np.stack([np.asarray(r[src[k]], float) for r in runs]) for k in keys}
    return out


def bootstrap_ci(x, level: float = LEVEL, resamples: int = 10_000, seed: int = 0):
    """Percentile interval of the mean of `x` (seeds, episodes) by a stratified bootstrap:
    the seeds drawn with replacement, then the episodes of each drawn seed. With one seed
    it is the ordinary bootstrap over episodes."""
    x = np.atleast_2d(np.asarray(x, float))
    n_seeds, n_eps = x.shape
    rng = np.random.default_rng(seed)
    s = rng.integers(0, n_seeds, (resamples, n_seeds, 1))
    e = rng.integers(0, n_eps, (resamples, n_seeds, n_eps))
    means = x[s, e].mean(axis=(1, 2))
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def summarise(scored: dict, training: dict | None = None) -> dict:
    """{policy: row}: for each measure of `scores` its mean and 95 % interval
    (`<measure>_mean`, `<measure>_ci`) and each seed's mean (`<measure>_per_seed`),
    seeds, episodes; `training` adds {policy: {"wall_s": [...], "env_steps": [...]}}
    per seed."""
    rows = {}
    for name, measures in scored.items():
        row = {"seeds": measures["return"].shape[0], "episodes": measures["return"].shape[1]}
        for k, x in measures.items():
            row[f"{k}_mean"] = float(x.mean())
            row[f"{k}_ci"] = bootstrap_ci(x)
            row[f"{k}_per_seed"] = x.mean(axis=1).tolist()
        row.update((training or {}).get(name, {}))
        rows[name] = row
    return rows


def evaluate(
    env,
    params,
    agents: dict,
    episodes: int = 16,
    seed: int = 0,
    baselines=("pd_cns", "zero", "random", "pretension"),
    training: dict | None = None,
) -> dict:
    """`summarise(scores(...))`: `agents` maps a name to one policy or to a list of them
    (one per training seed)."""
    agents = {k: [v] if isinstance(v, policies.Policy) else list(v) for k, v in agents.items()}
    return summarise(scores(env, params, agents, episodes, seed, baselines), training)


def _errors(row) -> list[str]:
    return [k[: -len("_mean")] for k in row if k.endswith(("_mm_mean", "_deg_mean"))]


def print_table(rows: dict, title: str) -> None:
    """Mean [95 % interval] of return and errors, fraction terminated, and training cost."""
    errors = _errors(next(iter(rows.values())))
    unit = {k: k.rsplit("_", 1)[1] for k in errors}
    head = [f"{'policy':11s} {'seeds':>5s} {'return':>26s}"]
    head += [f"{k.rsplit('_', 1)[0].replace('_', ' ') + ' [' + unit[k] + ']':>26s}" for k in errors]
    head += [f"{'terminated':>10s}"] + [f"{'training':>17s}"] * any(
        "wall_s" in r for r in rows.values()
    )
    print(f"\n== {title}\n" + " ".join(head))
    for name, r in rows.items():
        cells = [f"{name:11s} {r['seeds']:5d}"]
        for k in ["return", *errors]:
            lo, hi = r[f"{k}_ci"]
            cells.append(f"{r[k + '_mean']:9.3f} [{lo:7.3f}, {hi:7.3f}]".rjust(26))
        cells.append(f"{r['terminated_mean']:10.0%}")
        if "wall_s" in r:
            minutes, steps = np.mean(r["wall_s"]) / 60, np.mean(r["env_steps"]) / 1e6
            cells.append(f"{minutes:5.1f} min {steps:4.1f}M")
        print(" ".join(cells))


def learning_curve(history, path, title="PPO", baselines: dict | None = None) -> None:
    """Episode return against env steps (and the baselines as lines), PNG via Agg."""
    from matplotlib.figure import Figure

    steps = np.array([h["env_steps"] for h in history], float)
    ret = np.array([h["episode_return"] for h in history], float)
    fig = Figure(figsize=(6, 3.6), dpi=110)
    ax = fig.add_subplot()
    ok = np.isfinite(ret)
    ax.plot(steps[ok] / 1e6, ret[ok], color="0.7", lw=0.8, label="per iteration")
    if ok.sum() > 5:  # running median: one terminated episode outweighs hundreds of steps
        k = max(1, ok.sum() // 30)
        r = ret[ok]
        smooth = np.array([np.median(r[i - k + 1 : i + 1]) for i in range(k - 1, len(r))])
        ax.plot(steps[ok][k - 1 :] / 1e6, smooth, color="C0", lw=2, label=f"PPO (median of {k})")
    for i, (name, value) in enumerate((baselines or {}).items()):
        ax.axhline(value, ls="--", color=f"C{i + 1}", lw=1, label=name)
    ax.set_xlabel("env steps [millions]")
    ax.set_ylabel("episode return")
    ax.set_yscale("symlog", linthresh=1)
    ax.set_ylim(top=0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right", ncol=2)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(path, buf.getvalue())
