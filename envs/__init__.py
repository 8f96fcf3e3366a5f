"""Learning environments: an agent replaces the paper's virtual CNS (see README).

Importing this package registers the Gymnasium ids ``jaxphal/PhalangeTrack-v0`` and
``jaxphal/PhalangeReach-v0`` (``gymnasium.make`` and, with
``vectorization_mode="vector_entry_point"``, ``gymnasium.make_vec``). The JAX-native
envs are `PhalangeTrack` and `PhalangeReach` (gymnax API).
"""

import gymnasium

import jaxphal  # noqa: F401  (turns on float64)

from ._env import ENVS, OBS_SIZE, REASONS, EnvParams, EnvState, PhalangeEnv, PhalangeReach, PhalangeTrack, settle
from ._gym import PhalangeGymEnv, PhalangeVectorEnv, reset_key
from ._tasks import KIND_NAMES, Task

__all__ = [
    "ENVS", "IDS", "KIND_NAMES", "OBS_SIZE", "REASONS", "EnvParams", "EnvState", "PhalangeEnv",
    "PhalangeGymEnv", "PhalangeReach", "PhalangeTrack", "PhalangeVectorEnv", "Task", "reset_key",
    "settle",
]

IDS = {name: f"jaxphal/{name}-v0" for name in ENVS}
for _name, _id in IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(
            id=_id,
            entry_point="envs._gym:PhalangeGymEnv",
            vector_entry_point="envs._gym:PhalangeVectorEnv",
            kwargs={"task": _name},
            disable_env_checker=False,
        )
