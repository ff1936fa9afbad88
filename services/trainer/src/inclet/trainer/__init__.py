"""The InCLET trainer: PPO policies conditioned on task vectors, one run folder per run.

The subpackages, in the order the data flows (instruction -> task vector -> policy input -> PPO -> run folder):

- `vectors`: where a run's task vectors come from (oracle, one-hot, the encoder over HTTP), how its policy reads
  them (standardisation, principal components, the wrappers that append them to the state), their offline quality.
- `run`: one run, start to finish: its config and presets, the VecEnvs, PPO, evaluation, checkpoints.
- `runs`: many runs: the run store and folders, executing a stored run, Ray, experiment grids and their statistics.
- `outputs`: what a run leaves for people: its report, learning curve and rendered episodes.
- `api`, `web`: the HTTP service's JSON routes and pages (`main` builds the app, `settings` configures it).
- `cli`, `commands`: the `inclet-trainer` command line, one module per command.
"""

import os

# MuJoCo binds its OpenGL backend from MUJOCO_GL when it is first imported; unset, that is GLFW, which needs a
# display. Rendering episodes (`outputs.episodes`) is headless: Mesa's EGL, on the CPU, unless the caller chose
# a backend.
os.environ.setdefault("MUJOCO_GL", "egl")
