"""Gymnasium environments of InCLET: CLEVR-Robot and FrankaKitchen, with the paper's instruction sets, and BabyAI
GoToLocal, whose missions the level writes.

Importing this package registers ``inclet/ClevrRobot-v0``, ``inclet/FrankaKitchen-v0`` and
``inclet/BabyAI-GoToLocal-v0``. Entry points are strings, so MuJoCo scenes, gymnasium-robotics and minigrid load
only when an environment is made. The instruction
sets are in :mod:`inclet.envs.instructions`; many scenes in one process: :func:`inclet.envs.vector.make_vec`.
"""

from gymnasium.envs.registration import register, registry

CLEVR_ROBOT_ID = "inclet/ClevrRobot-v0"
FRANKA_KITCHEN_ID = "inclet/FrankaKitchen-v0"
BABYAI_GOTOLOCAL_ID = "inclet/BabyAI-GoToLocal-v0"
# Gymnasium id -> instruction-set name (the ``env`` argument of inclet.envs.instructions).
ENV_OF_ID = {
    CLEVR_ROBOT_ID: "clevr_robot",
    FRANKA_KITCHEN_ID: "franka_kitchen",
    BABYAI_GOTOLOCAL_ID: "babyai_gotolocal",
}
# Gymnasium id -> a VecEnv stepping many of its scenes natively; other ids get inclet.envs.vector.ThreadedVecEnv.
VEC_ENTRY_POINTS = {CLEVR_ROBOT_ID: "inclet.envs.clevr_robot_vec:ClevrRobotVecEnv"}

if CLEVR_ROBOT_ID not in registry:  # re-importing (e.g. importlib.reload) must not warn about re-registration
    register(id=CLEVR_ROBOT_ID, entry_point="inclet.envs.clevr_robot:ClevrRobotEnv")
if FRANKA_KITCHEN_ID not in registry:
    register(id=FRANKA_KITCHEN_ID, entry_point="inclet.envs.franka_kitchen:FrankaKitchenEnv")
if BABYAI_GOTOLOCAL_ID not in registry:
    register(id=BABYAI_GOTOLOCAL_ID, entry_point="inclet.envs.babyai:BabyAIGoToLocalEnv")

__all__ = ["BABYAI_GOTOLOCAL_ID", "CLEVR_ROBOT_ID", "ENV_OF_ID", "FRANKA_KITCHEN_ID", "VEC_ENTRY_POINTS"]
