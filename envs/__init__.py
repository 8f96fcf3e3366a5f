"""Learning environments: an agent replaces the paper's virtual CNS.

`import jaxphal` registers the Gymnasium ids ``jaxphal/<task>-v0`` for the tasks
PhalangeTrack, PhalangeReach (the paper's phalange) and FingerPose, FingerReach,
FingerTrack (the three-segment finger) (``gymnasium.make`` and, with
``vectorization_mode="vector_entry_point"``, ``gymnasium.make_vec``). The JAX-native
envs are the classes of the same names (gymnax API).
"""

if __name__ != "jaxphal.envs":  # the checkout's envs/ is installed as jaxphal.envs
    raise ImportError(f"import jaxphal.envs, not {__name__} (one copy of every module)")


import jaxphal

from ._env import (
    OBS_SIZE,
    REASONS,
    Draw,
    EnvParams,
    EnvState,
    PhalangeEnv,
    PhalangeReach,
    PhalangeTrack,
    Randomisation,
    hold,
    plant_physics,
    settle,
)
from ._finger import FingerEnv, FingerPose, FingerReach, FingerTrack
from ._gym import ENVS, PhalangeGymEnv, PhalangeVectorEnv, activation, reset_key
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
    "Draw",
    "EnvParams",
    "EnvState",
    "FingerEnv",
    "FingerPose",
    "FingerReach",
    "FingerTrack",
    "PhalangeEnv",
    "PhalangeGymEnv",
    "PhalangeReach",
    "PhalangeTrack",
    "PhalangeVectorEnv",
    "Randomisation",
    "Task",
    "hold",
    "plant_physics",
    "reset_key",
    "settle",
]

IDS = {task: env_id for env_id, task in jaxphal.GYM_IDS.items()}
