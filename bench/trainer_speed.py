"""PPO steps/s on CLEVR-Robot: one run in this process vs the same run through Ray, and two runs at once on Ray.

Every run trains `oracle` (no encoder in the loop) with the trainer's defaults (16 env processes), no periodic
evaluation or checkpoint, so the figures are the training loop's own. Each path goes through `execute_run`, which
records the run's steps/s (from its first step to its last) in `status.json`; wall time includes the start of the
env processes and, on Ray, of the run's worker. The local Ray is started before timing starts.

    .venv/bin/python bench/trainer_speed.py              # ~3 min on 2 cores
    .venv/bin/python bench/trainer_speed.py --steps 163840 --repeats 3
"""

import argparse
import tempfile
import time
from pathlib import Path

from inclet.trainer.config import RunConfig
from inclet.trainer.runs import RunState, RunStore, execute_run
from inclet.trainer.scheduler import RayRuns
from inclet.trainer.settings import TrainerSettings


def config(steps: int, seed: int = 0) -> RunConfig:
    fields = {"eval_every": 0, "eval_episodes": 1, "checkpoint_every": 10**9}
    return RunConfig(env="clevr_robot", method="oracle", total_steps=steps, seed=seed, **fields)


def in_process(steps: int, root: Path, settings: TrainerSettings) -> tuple[RunState, float]:
    store = RunStore(root)
    run_id = store.create(config(steps)).id
    start = time.perf_counter()
    execute_run(store, run_id, settings.encoder())
    wall = time.perf_counter() - start
    state = store.get(run_id)
    assert state is not None and state.status == "SUCCEEDED", state
    return state, wall


def on_ray(runs: RayRuns, configs: list[RunConfig]) -> tuple[list[RunState], float]:
    start = time.perf_counter()
    ids = [runs.submit(c).id for c in configs]
    runs.wait(ids)
    wall = time.perf_counter() - start
    states = [runs.store.get(i) for i in ids]
    assert all(s is not None and s.status == "SUCCEEDED" for s in states), states
    return states, wall  # type: ignore[return-value]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=81_920, help="Steps per run (whole rollouts of 2,048).")
    parser.add_argument("--repeats", type=int, default=2, help="Alternating measurements of each single-run path.")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        settings = TrainerSettings(runs_dir=root / "ray")
        runs = RayRuns(RunStore(settings.runs_dir), settings.encoder(), settings)
        try:
            local: list[tuple[RunState, float]] = []
            ray: list[tuple[RunState, float]] = []
            # Alternate the two, so that a load change on a shared machine hits both alike; report the best of each.
            for _ in range(args.repeats):
                local.append(in_process(args.steps, root / "local", settings))
                states, wall = on_ray(runs, [config(args.steps)])
                ray.append((states[0], wall))
            best_local = max(local, key=lambda r: r[0].steps_per_s)
            best_ray = max(ray, key=lambda r: r[0].steps_per_s)
            # Two runs at once: each reserves one CPU, so both fit on a 2-core machine.
            runs.run_cpus = 1
            pair, pair_wall = on_ray(runs, [config(args.steps, seed) for seed in (0, 1)])
        finally:
            runs.close()

    print(f"PPO on CLEVR-Robot, oracle, 16 env processes, {args.steps:,} steps per run, best of {args.repeats}:")
    print(f"  in process:      {best_local[0].steps_per_s:7.0f} steps/s  (wall {best_local[1]:5.1f} s)")
    print(f"  through Ray:     {best_ray[0].steps_per_s:7.0f} steps/s  (wall {best_ray[1]:5.1f} s)")
    gap = 100 * (1 - best_ray[0].steps_per_s / best_local[0].steps_per_s)
    print(f"  Ray's cost:      {gap:6.1f} %  (target: within 5 %)")
    each = ", ".join(f"{s.steps_per_s:.0f}" for s in pair)
    total = 2 * args.steps / pair_wall
    print(f"  two runs at once on Ray: {each} steps/s each; {total:.0f} steps/s together by wall ({pair_wall:.1f} s)")


if __name__ == "__main__":
    main()
