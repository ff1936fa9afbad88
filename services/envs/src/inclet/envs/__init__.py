"""Gymnasium environments of InCLET: CLEVR-Robot and FrankaKitchen, with the paper's instruction sets, and the
declarations that let the trainer train on any language-conditioned env (BabyAI GoToLocal among them).

Importing this package registers ``inclet/ClevrRobot-v0`` and ``inclet/FrankaKitchen-v0``. Entry points are
strings, so MuJoCo scenes and gymnasium-robotics load only when an environment is made. The instruction sets are
in :mod:`inclet.envs.instructions`; the contract for any env in :mod:`inclet.envs.declaration`; many scenes in one
process: :func:`inclet.envs.vector.make_vec`.
"""

from gymnasium.envs.registration import register, registry

CLEVR_ROBOT_ID = "inclet/ClevrRobot-v0"
FRANKA_KITCHEN_ID = "inclet/FrankaKitchen-v0"
# The minigrid level the built-in `babyai_gotolocal` declares (inclet.envs.declaration.builtin).
BABYAI_GOTOLOCAL_LEVEL = "BabyAI-GoToLocal-v0"
# The Gymnasium id of each built-in env name (the `env` argument of inclet.envs.instructions), and back.
GYM_ID_OF_ENV = {
    "clevr_robot": CLEVR_ROBOT_ID,
    "franka_kitchen": FRANKA_KITCHEN_ID,
    "babyai_gotolocal": BABYAI_GOTOLOCAL_LEVEL,
}
ENV_OF_ID = {gym_id: env for env, gym_id in GYM_ID_OF_ENV.items()}
# Gymnasium id -> a VecEnv stepping many of its scenes natively; other ids get inclet.envs.vector.ThreadedVecEnv.
VEC_ENTRY_POINTS = {CLEVR_ROBOT_ID: "inclet.envs.clevr_robot_vec:ClevrRobotVecEnv"}

if CLEVR_ROBOT_ID not in registry:  # re-importing (e.g. importlib.reload) must not warn about re-registration
    register(id=CLEVR_ROBOT_ID, entry_point="inclet.envs.clevr_robot:ClevrRobotEnv")
if FRANKA_KITCHEN_ID not in registry:
    register(id=FRANKA_KITCHEN_ID, entry_point="inclet.envs.franka_kitchen:FrankaKitchenEnv")

__all__ = [
    "BABYAI_GOTOLOCAL_LEVEL",
    "CLEVR_ROBOT_ID",
    "ENV_OF_ID",
    "FRANKA_KITCHEN_ID",
    "GYM_ID_OF_ENV",
    "VEC_ENTRY_POINTS",
]
