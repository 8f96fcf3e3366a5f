"""Stable-Baselines3's PPO with its default hyper-parameters, as an external reference.

    pip install -e ".[sb3]"                     # stable-baselines3 and torch
    jaxphal train --algo sb3 --env PhalangeTrack --out runs/sb3 --steps 300000
    jaxphal evaluate --checkpoint runs/sb3/model.zip runs/track/best.eqx --episodes 64

`learn` trains SB3's `PPO("MlpPolicy", env)` on one Gymnasium env (`gym.make(id)`, the
normalised float32 action space) and writes --out: model.zip (atomically, every
`save_every` env steps and at the end) and run.json (settings, env steps, wall time,
the mean episode return after each rollout). `as_policy` runs a saved model's
deterministic action inside `policies.rollout` (one host callback per step for the
whole batch), so `jaxphal evaluate` scores it on the same episodes as every other
policy.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxphal.envs import policies
from jaxphal.files import write_atomic, write_json

OUTPUTS = ("model.zip", "run.json")


def _sb3():
    try:
        import stable_baselines3
    except ImportError:
        raise ImportError(
            "stable-baselines3 is not installed: pip install 'jaxphal[sb3]'"
        ) from None
    return stable_baselines3


@dataclasses.dataclass(frozen=True)
class SB3Config:
    env: str = "PhalangeTrack"
    total_steps: int = 300_000
    seed: int = 0

    def __post_init__(self):
        from .ppo import check_fields

        check_fields(self, ("total_steps", "seed"))


def learn(cfg: SB3Config, out: Path, *, progress: bool = True, save_every: int = 50_000) -> dict:
    """Train SB3 PPO (defaults) for `cfg`; returns run.json's contents."""
    import gymnasium as gym
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from tqdm.auto import tqdm

    import jaxphal
    from jaxphal.files import clear_outputs

    sb3 = _sb3()
    out = Path(out)
    clear_outputs(out, OUTPUTS)
    env_id = {task: i for i, task in jaxphal.GYM_IDS.items()}[cfg.env]
    model = sb3.PPO("MlpPolicy", Monitor(gym.make(env_id)), seed=cfg.seed, verbose=0)
    run = {"sb3": dataclasses.asdict(cfg), "versions": {"stable_baselines3": sb3.__version__}}
    history, t0 = [], time.perf_counter()
    bar = tqdm(total=cfg.total_steps, disable=not progress, unit="step", desc=f"SB3 {cfg.env}")

    def save():
        buf = out / ".model.tmp.zip"
        model.save(buf)
        write_atomic(out / "model.zip", buf.read_bytes())
        buf.unlink()
        write_json(out / "run.json", {**run, "history": history})

    class Log(BaseCallback):
        def _on_rollout_end(self):
            ep = [e["r"] for e in self.model.ep_info_buffer]
            history.append(
                {
                    "env_steps": self.num_timesteps,
                    "wall_s": time.perf_counter() - t0,
                    "episode_return": float(np.mean(ep)) if ep else float("nan"),
                }
            )
            bar.update(self.num_timesteps - bar.n)
            bar.set_postfix(ret=f"{history[-1]['episode_return']:.2f}")
            n = self.num_timesteps
            if n // save_every > (n - model.n_steps) // save_every:
                save()

        def _on_step(self):
            return True

    model.learn(cfg.total_steps, callback=Log())
    bar.close()
    history.append({"env_steps": model.num_timesteps, "wall_s": time.perf_counter() - t0})
    save()
    return {**run, "history": history}


def load(path: str | Path):
    """(model, run.json) of a `learn` run's model.zip."""
    path = Path(path)
    model = _sb3().PPO.load(path, device="cpu")
    return model, json.loads(path.with_name("run.json").read_text())


class SB3Policy(policies.Policy):
    """An SB3 model's deterministic action x in [-1, 1]^n as the activation (x + 1) / 2,
    as the Gymnasium env applies it (observations cast to float32 as it does), through a
    host callback."""

    model: Any = eqx.field(static=True)
    name = "sb3_ppo"

    def _predict(self, obs):
        x, _ = self.model.predict(
            np.asarray(obs, np.float32).reshape(-1, obs.shape[-1]), deterministic=True
        )
        return np.asarray(x, np.float64).reshape(obs.shape[:-1] + (x.shape[-1],))

    def act(self, key, ps, obs, s, params):
        shape = jax.ShapeDtypeStruct((params.physics.n_mtu,), jnp.float64)
        x = jax.pure_callback(self._predict, shape, obs, vmap_method="expand_dims")
        return jnp.clip((x + 1.0) / 2.0, 0.0, 1.0), ps


as_policy = SB3Policy
