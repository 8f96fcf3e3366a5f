"""Score a trained agent next to the baselines on fixed seeds.

    jaxphal evaluate --checkpoint runs/track/best.eqx [--episodes 16]

Every policy runs the same episodes (the same reset keys, so the same tasks) of the
checkpoint's env with its default params: the trained PPO agent (mean action), the
paper's PD CNS (`envs.policies.pd_cns`, gains of the env's physics config), zero,
uniform random, and holding the pre-tension. Prints a table (mean and standard
deviation of the return, mean tip error over the steps before any termination,
fraction of episodes terminated) and with --json writes it.
"""

from __future__ import annotations

import jax
import numpy as np

from jaxphal.envs import policies
from jaxphal.files import write_atomic


def evaluate(
    env,
    params,
    agents: dict,
    episodes: int = 16,
    seed: int = 0,
    baselines=("pd_cns", "zero", "random", "pretension"),
) -> dict:
    """{policy name: {return_mean, return_std, tip_error_mm, terminated, episodes}}."""
    pols = dict(agents)
    pols.update({name: policies.BASELINES[name]() for name in baselines})
    key = jax.random.PRNGKey(seed)
    rows = {}
    for name, pol in pols.items():
        res = policies.rollout(env, pol, params, key, episodes)
        ret = np.asarray(res["return"])
        rows[name] = {
            "return_mean": float(ret.mean()),
            "return_std": float(ret.std()),
            "tip_error_mm": float(np.asarray(res["mean_tip_error_mm"]).mean()),
            "terminated": float(np.asarray(res["terminated"]).mean()),
            "episodes": episodes,
        }
    return rows


def print_table(rows: dict, title: str) -> None:
    print(f"\n== {title}")
    print(f"{'policy':12s} {'return':>18s} {'tip error [mm]':>15s} {'terminated':>11s}")
    for name, r in rows.items():
        print(
            f"{name:12s} {r['return_mean']:10.2f} ± {r['return_std']:6.2f} "
            f"{r['tip_error_mm']:15.3f} {r['terminated']:10.0%}"
        )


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
