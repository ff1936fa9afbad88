"""The InCLET trainer: PPO policies conditioned on task vectors, one run folder per run.

The modules, in the order the data flows (instruction -> encoder vector -> policy input -> PPO -> run folder):

- `config`: what a run trains and how (`RunConfig`); `settings`, `connection`: the service and its encoder link.
- `conditioning`: a vector per instruction (oracle, one-hot, encoder) and the wrappers that append it to the state;
  `standardization`: the per-dimension scaling of encoder vectors.
- `env_factory`: the VecEnvs a run trains and evaluates on; `policy`: how the nets read `[state, vector]`.
- `ppo`: the PPO a run trains; `callbacks`: what happens between its steps; `checkpoints`: save and resume.
- `evaluation`: success rates of a policy on one split; `evaluator`: a run's evaluations, recorded.
- `training`: `train()`, one run start to finish; `listener`: what a caller hears from it.
- `run_folder`: the files of a run folder; `environment_record`: its `environment.json`; `report`: its
  `report.md`.
- `runs`: the run store and `execute_run`; `scheduler`: runs on Ray; `main`, `api`: the HTTP service.
- `experiment`: a grid of runs and its results; `vector_quality`: offline scores of task vectors.
- `render`: an episode of a trained policy as frames and a GIF, and the clips of a run's report.
- `cli`, `commands`: the `inclet-trainer` command line, one module per command.
"""

import os

# MuJoCo binds its OpenGL backend from MUJOCO_GL when it is first imported; unset, that is GLFW, which needs a
# display. Rendering episodes (`render`) is headless: Mesa's EGL, on the CPU, unless the caller chose a backend.
os.environ.setdefault("MUJOCO_GL", "egl")
