"""Learning environments: an agent replaces the paper's virtual CNS.

`import jaxphal` registers the Gymnasium ids ``jaxphal/PhalangeTrack-v0`` and
``jaxphal/PhalangeReach-v0`` (``gymnasium.make`` and, with
``vectorization_mode="vector_entry_point"``, ``gymnasium.make_vec``). The JAX-native
envs are `PhalangeTrack` and `PhalangeReach` (gymnax API).
"""

if __name__ != "jaxphal.envs":  # the checkout's envs/ is installed as jaxphal.envs
    raise ImportError(f"import jaxphal.envs, not {__name__} (one copy of every module)")


import jaxphal

from ._env import (
    ENVS,
    OBS_SIZE,
    REASONS,
    EnvParams,
    EnvState,
    PhalangeEnv,
    PhalangeReach,
    PhalangeTrack,
    settle,
)
from ._gym import PhalangeGymEnv, PhalangeVectorEnv, activation, reset_key
from ._gymnax import as_gymnax
from ._tasks import KIND_NAMES, Task

__all__ = [
    "activation",
    "as_gymnax",
    "ENVS",
    "IDS",
    "KIND_NAMES",
    "OBS_SIZE",
    "REASONS",
    "EnvParams",
    "EnvState",
    "PhalangeEnv",
    "PhalangeGymEnv",
    "PhalangeReach",
    "PhalangeTrack",
    "PhalangeVectorEnv",
    "Task",
    "reset_key",
    "settle",
]

IDS = {task: env_id for env_id, task in jaxphal.GYM_IDS.items()}
