"""The PPO agent: actor-critic MLPs, observation normaliser, checkpoints."""

from __future__ import annotations

import dataclasses
import io
import json
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

from jaxphal.envs.policies import Policy
from jaxphal.files import write_atomic

DTYPE = jnp.float32  # the networks run in float32 (the env in float64)


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    obs_size: int
    num_actions: int = 4
    hidden: int = 128
    depth: int = 2
    init_mean: float = 0.1  # initial mean activation (the pre-tension, F_PT / F_max)
    init_std: float = 0.05


class Normaliser(eqx.Module):
    """Running mean and variance of the observations (Welford, merged per batch)."""

    mean: Float[Array, " obs"]
    var: Float[Array, " obs"]
    count: Float[Array, ""]

    @classmethod
    def init(cls, size: int) -> Normaliser:
        return cls(jnp.zeros(size), jnp.ones(size), jnp.asarray(1e-4))

    def update(self, batch: Float[Array, "b obs"]) -> Normaliser:
        n = batch.shape[0]
        b_mean, b_var = jnp.mean(batch, 0), jnp.var(batch, 0)
        total = self.count + n
        delta = b_mean - self.mean
        mean = self.mean + delta * n / total
        m2 = self.var * self.count + b_var * n + delta**2 * self.count * n / total
        return Normaliser(mean, m2 / total, total)

    def __call__(self, obs):
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)


class ActorCritic(eqx.Module):
    """Gaussian policy over pre-clip activations (state-independent log std) and a
    value function, as two MLPs on the normalised observation."""

    actor: eqx.nn.MLP
    critic: eqx.nn.MLP
    log_std: Float[Array, " act"]
    norm: Normaliser

    def __init__(self, cfg: AgentConfig, key: PRNGKeyArray):
        ka, kc = jax.random.split(key)
        mlp = lambda out, k: eqx.nn.MLP(
            cfg.obs_size,
            out,
            cfg.hidden,
            cfg.depth,  # noqa: E731
            activation=jnp.tanh,
            key=k,
            dtype=DTYPE,
        )
        actor = mlp(cfg.num_actions, ka)
        last = actor.layers[-1]
        # Small last layer, bias at the initial mean: the first policy holds F_PT.
        actor = eqx.tree_at(
            lambda m: (m.layers[-1].weight, m.layers[-1].bias),
            actor,
            (last.weight * 0.01, jnp.full(cfg.num_actions, cfg.init_mean, DTYPE)),
        )
        self.actor = actor
        self.critic = mlp("scalar", kc)
        self.log_std = jnp.full(cfg.num_actions, jnp.log(cfg.init_std), DTYPE)
        self.norm = Normaliser.init(cfg.obs_size)

    def __call__(self, obs):
        x = self.norm(obs).astype(DTYPE)
        return self.actor(x), self.critic(x), self.log_std

    def act(self, obs, key=None):
        """Activation a in [0, 1]^4: the mean (key None) or a sample."""
        mean, _, log_std = self(obs)
        raw = (
            mean
            if key is None
            else mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, DTYPE)
        )
        return jnp.clip(raw.astype(jnp.float64), 0.0, 1.0)


def log_prob(mean, log_std, raw):
    z = (raw - mean) / jnp.exp(log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


def save_tree(path: str | Path, tree) -> None:
    """The array leaves of `tree` (`eqx.tree_serialise_leaves`), written atomically."""
    buf = io.BytesIO()
    eqx.tree_serialise_leaves(buf, tree)
    write_atomic(path, buf.getvalue())


def load_tree(path: str | Path, like):
    """`save_tree`'s file read into the structure of `like`."""
    with open(path, "rb") as f:
        return eqx.tree_deserialise_leaves(f, like)


def save(path: str | Path, model: ActorCritic, meta: dict) -> None:
    """`path` (.eqx leaves) and `path`.json (config, metadata), each written atomically."""
    path = Path(path)
    save_tree(path, model)
    write_atomic(path.with_suffix(".json"), json.dumps(meta, indent=2) + "\n")


def load(path: str | Path) -> tuple[ActorCritic, dict]:
    """The model and metadata written by `save`."""
    path = Path(path)
    meta = json.loads(path.with_suffix(".json").read_text())
    like = ActorCritic(AgentConfig(**meta["agent"]), jax.random.PRNGKey(0))
    return load_tree(path, like), meta


class Agent(Policy):
    """The trained agent (mean action) as an `envs.policies.Policy`."""

    model: ActorCritic
    name = "ppo"

    def act(self, key, ps, obs, s, params):
        return self.model.act(obs), ps


as_policy = Agent
