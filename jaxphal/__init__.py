"""jaxphal: a differentiable JAX simulator of a phalange moved by four muscle-tendon units.

Importing jaxphal turns on float64 (`jax_enable_x64`): the model is stiff and needs it.
It also registers the Gymnasium ids ``jaxphal/PhalangeTrack-v0`` and
``jaxphal/PhalangeReach-v0`` (the envs themselves load on first use, from
`jaxphal.envs`).
"""

__version__ = "0.2.0"

import jax

jax.config.update("jax_enable_x64", True)

from ._config import (  # noqa: E402
    ConfigError, case_names, case_path, dumps, from_dict, get_param, load_config, set_param,
    to_dict,
)
from ._params import MTU, Config, Controller, Drive, Joint, Options, Params, Path, Phalange  # noqa: E402
from ._solve import RESULTS, Energy, SimulationError, Stats, Trajectory, simulate, solve  # noqa: E402
from ._grad import rollout  # noqa: E402
from ._sweep import SweepResult, sweep  # noqa: E402

__all__ = [
    "MTU", "RESULTS", "Config", "ConfigError", "Controller", "Drive", "Energy", "Joint",
    "Options", "Params", "Path", "Phalange", "SimulationError", "Stats", "SweepResult",
    "Trajectory", "case_names", "case_path", "dumps", "from_dict", "get_param", "load_config",
    "rollout", "set_param", "simulate", "solve", "sweep", "to_dict",
]

# Gymnasium ids -> task names of `jaxphal.envs.ENVS` (entry points as strings: nothing of
# jaxphal.envs is imported until an env is made).
GYM_IDS = {"jaxphal/PhalangeTrack-v0": "PhalangeTrack", "jaxphal/PhalangeReach-v0": "PhalangeReach"}


def _register_gym_ids() -> None:
    from gymnasium.envs.registration import register, registry

    for env_id, task in GYM_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point="jaxphal.envs._gym:PhalangeGymEnv",
                     vector_entry_point="jaxphal.envs._gym:PhalangeVectorEnv",
                     kwargs={"task": task}, disable_env_checker=False)


_register_gym_ids()
