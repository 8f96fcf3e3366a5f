"""jaxphal: a differentiable JAX simulator of a phalange moved by four muscle-tendon units.

Importing jaxphal turns on float64 (`jax_enable_x64`): the model is stiff and needs it.
It also registers the Gymnasium ids ``jaxphal/PhalangeTrack-v0``,
``jaxphal/PhalangeReach-v0``, ``jaxphal/FingerPose-v0``, ``jaxphal/FingerReach-v0`` and
``jaxphal/FingerTrack-v0``. Everything else loads on first use (the names below are
imported lazily), so `import jaxphal` and the command line's quick answers stay fast.
"""

from __future__ import annotations

__version__ = "0.2.0"

import importlib
from typing import TYPE_CHECKING

import jax

jax.config.update("jax_enable_x64", True)

# Public name -> the module that defines it.
_EXPORTS = {
    "ConfigError": "_config",
    "case_names": "_config",
    "case_path": "_config",
    "dumps": "_config",
    "from_dict": "_config",
    "get_param": "_config",
    "load_config": "_config",
    "set_param": "_config",
    "to_dict": "_config",
    "MTU": "_params",
    "Config": "_params",
    "Controller": "_params",
    "Drive": "_params",
    "Joint": "_params",
    "Options": "_params",
    "Params": "_params",
    "Path": "_params",
    "Phalange": "_params",
    "RESULTS": "_solve",
    "Energy": "_solve",
    "SimulationError": "_solve",
    "Stats": "_solve",
    "Trajectory": "_solve",
    "simulate": "_solve",
    "solve": "_solve",
    "status": "_solve",
    "rollout": "_grad",
    "SweepResult": "_sweep",
    "sweep": "_sweep",
    "desired_angle": "_paths",
    "desired_tip": "_paths",
}
_SUBMODULES = ("plant", "files", "cache", "bench", "envs", "train")
__all__ = [
    "Config",
    "ConfigError",
    "Controller",
    "Drive",
    "Energy",
    "Joint",
    "MTU",
    "Options",
    "Params",
    "Path",
    "Phalange",
    "RESULTS",
    "SimulationError",
    "Stats",
    "SweepResult",
    "Trajectory",
    "case_names",
    "case_path",
    "desired_angle",
    "desired_tip",
    "dumps",
    "from_dict",
    "get_param",
    "load_config",
    "rollout",
    "set_param",
    "status",
    "simulate",
    "solve",
    "sweep",
    "to_dict",
]

if TYPE_CHECKING:
    from ._config import (
        ConfigError,
        case_names,
        case_path,
        dumps,
        from_dict,
        get_param,
        load_config,
        set_param,
        to_dict,
    )
    from ._grad import rollout
    from ._params import MTU, Config, Controller, Drive, Joint, Options, Params, Path, Phalange
    from ._paths import desired_angle, desired_tip
    from ._solve import (
        RESULTS,
        Energy,
        SimulationError,
        Stats,
        Trajectory,
        simulate,
        solve,
        status,
    )
    from ._sweep import SweepResult, sweep


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f".{name}", __name__)
    raise AttributeError(f"module 'jaxphal' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_EXPORTS, *_SUBMODULES])


# Gymnasium ids -> task names of `jaxphal.envs.ENVS` (entry points as strings: nothing of
# jaxphal.envs is imported until an env is made).
_TASKS = ("PhalangeTrack", "PhalangeReach", "FingerPose", "FingerReach", "FingerTrack")
GYM_IDS = {f"jaxphal/{task}-v0": task for task in _TASKS}


def _register_gym_ids() -> None:
    from gymnasium.envs.registration import register, registry

    for env_id, task in GYM_IDS.items():
        if env_id not in registry:
            register(
                id=env_id,
                entry_point="jaxphal.envs._gym:PhalangeGymEnv",
                vector_entry_point="jaxphal.envs._gym:PhalangeVectorEnv",
                kwargs={"task": task},
                disable_env_checker=False,
            )


_register_gym_ids()
