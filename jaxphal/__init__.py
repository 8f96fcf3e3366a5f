"""jaxphal: a differentiable JAX simulator of a phalange moved by four muscle-tendon units.

Importing jaxphal turns on float64 (`jax_enable_x64`): the model is stiff and needs it.
"""

import jax

jax.config.update("jax_enable_x64", True)

from ._config import ConfigError, dumps, from_dict, get_param, load_config, set_param, to_dict  # noqa: E402
from ._params import MTU, Config, Controller, Drive, Joint, Options, Params, Path, Phalange  # noqa: E402
from ._solve import RESULTS, Energy, SimulationError, Stats, Trajectory, simulate, solve  # noqa: E402
from ._grad import rollout  # noqa: E402
from ._sweep import SweepResult, sweep  # noqa: E402

__all__ = [
    "MTU", "RESULTS", "Config", "ConfigError", "Controller", "Drive", "Energy", "Joint",
    "Options", "Params", "Path", "Phalange", "SimulationError", "Stats", "SweepResult",
    "Trajectory", "dumps", "from_dict", "get_param", "load_config", "rollout", "set_param",
    "simulate", "solve", "sweep", "to_dict",
]
__version__ = "0.1.0"
