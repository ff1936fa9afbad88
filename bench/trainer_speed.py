"""PPO steps/s against the physics' own pace, and where a run's time goes: batched envs vs forked env processes.

Measured, all in one run of this script:
- the bound: the bare CLEVR-Robot loop (random pushes, resets included) in one process, times the cores used;
- PPO on CLEVR-Robot through `execute_run` (the product's own path), oracle and an encoder method (`inclet`, its
  vectors prefetched from a table, so no encoder is in the loop), with `vec_env=batched` (the default) and
  `vec_env=subproc` with SB3's own rollout loop and update (16 forked env processes: the default before),
  alternating, best of `--repeats`; each run's time split into physics, env Python, policy forward, PPO update,
  evaluation and inter-process traffic;
- the same run through Ray, and two runs at once on Ray (one CPU each);
- FrankaKitchen, batched (threaded) vs subproc, against its own bound.

    .venv/bin/python bench/trainer_speed.py                 # ~10 min on 2 cores
    .venv/bin/python bench/trainer_speed.py --steps 40960 --repeats 1 --no-ray --no-kitchen
    .venv/bin/python bench/trainer_speed.py --paths batched --repeats 3 --no-ray --no-kitchen   # the default path
"""

import argparse
import json
import os
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import SubprocVecEnv

import inclet.envs
from inclet.envs import instructions as ins
from inclet.envs.vector import InProcessVecEnv
from inclet.trainer.run.config import RunConfig
from inclet.trainer.run.envs import reserved_cpus
from inclet.trainer.run.evaluation import Evaluator
from inclet.trainer.run.ppo import RunPPO
from inclet.trainer.runs.execute import execute_run
from inclet.trainer.runs.store import RunState, RunStore
from inclet.trainer.settings import TrainerSettings


def bare_loop(env_id: str, steps: int) -> float:
    """Steps/s of one env in this process, random actions, resets inside the timed loop."""
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


@contextmanager
def profiled() -> Iterator[dict[str, float]]:
    """Seconds spent in each stage of the runs trained inside the block (class methods wrapped with timers)."""
    totals: dict[str, float] = defaultdict(float)
    patches: list[tuple[type, str, Callable]] = []
    evaluating = [False]  # evaluation's env steps count as evaluation, not as the rollout's

    def timed(cls: type, name: str, key: str) -> None:
        original = getattr(cls, name)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if evaluating[0] and key != "evaluation":
                return original(*args, **kwargs)
            evaluating[0] = key == "evaluation"
            start = time.perf_counter()
            try:
                return original(*args, **kwargs)
            finally:
                totals[key] += time.perf_counter() - start
                if key == "evaluation":
                    evaluating[0] = False

        patches.append((cls, name, original))
        setattr(cls, name, wrapper)

    timed(InProcessVecEnv, "_parallel", "physics")
    timed(InProcessVecEnv, "step_wait", "env step")
    timed(SubprocVecEnv, "step_wait", "env step")
    timed(RunPPO, "collect_rollouts", "collect")  # its own loop, or SB3's that it calls
    timed(RunPPO, "train", "PPO update")
    timed(Evaluator, "__call__", "evaluation")
    try:
        yield totals
    finally:
        for cls, name, original in reversed(patches):
            setattr(cls, name, original)


@contextmanager
def sb3_loops() -> Iterator[None]:
    """Runs inside the block take SB3's own rollout loop and update, as every run did before `RunPPO`."""
    ours = RunPPO.collect_rollouts, RunPPO.train
    RunPPO.collect_rollouts, RunPPO.train = PPO.collect_rollouts, PPO.train
    try:
        yield
    finally:
        RunPPO.collect_rollouts, RunPPO.train = ours


def stage_table(totals: dict[str, float], steps: int, wall: float) -> dict[str, float]:
    """Microseconds per env step, by stage. `env step` of a batched env splits into physics and its Python; the
    wrapped VecEnv chain (conditioning, monitor, normalisation) is the rest of the rollout's env time."""
    us = {k: 1e6 * v / steps for k, v in totals.items()}
    table = {}
    if "physics" in us:
        table["physics"] = us["physics"]
        table["env Python"] = us["env step"] - us["physics"]
    else:
        table["physics + inter-process traffic (env processes)"] = us.get("env step", 0.0)
    rollout_env = us.get("env step", 0.0)
    table["policy forward + buffer + wrappers"] = us.get("collect", 0.0) - rollout_env
    table["PPO update"] = us.get("PPO update", 0.0)
    table["evaluation"] = us.get("evaluation", 0.0)
    table["rest (start, checkpoints, logging)"] = 1e6 * wall / steps - sum(table.values())
    table["total"] = 1e6 * wall / steps
    return table


def run_config(
    method: str, steps: int, vec_env: str, env: str = "clevr_robot", seed: int = 0, **extra: Any
) -> RunConfig:
    # One evaluation (the final one) and no checkpoints but the last, so the figures are the training loop's.
    fields = {"eval_every": 0, "eval_episodes": 40, "checkpoint_every": 10**9, "vec_env": vec_env, **extra}
    return RunConfig(env=env, method=method, total_steps=steps, seed=seed, **fields)


def in_process(config: RunConfig, root: Path, settings: TrainerSettings) -> tuple[RunState, float, dict[str, float]]:
    """A run trained here, its wall time and its stages; a `subproc` run as before (SB3's loops)."""
    store = RunStore(root)
    run_id = store.create(config).id
    with sb3_loops() if config.vec_env == "subproc" else nullcontext(), profiled() as totals:
        start = time.perf_counter()
        execute_run(store, run_id, settings.encoder())
        wall = time.perf_counter() - start
    state = store.get(run_id)
    assert state is not None and state.status == "SUCCEEDED", state
    return state, wall, stage_table(totals, config.total_steps, wall)


def vector_table(path: Path, env: str) -> str:
    """Fixed 16-d vectors for every instruction of `env`, as a run's `vector_table` (no encoder in the loop)."""
    rng = np.random.default_rng(0)
    path.write_text(json.dumps({t: rng.normal(size=16).tolist() for t in ins.instruction_texts(env)}))
    return str(path)


def print_profile(title: str, tables: dict[str, dict[str, float]]) -> None:
    print(f"\n{title} (microseconds per env step)")
    names = list(tables)
    print("| stage | " + " | ".join(names) + " |")
    print("|---|" + "---:|" * len(names))
    rows = list(dict.fromkeys(k for t in tables.values() for k in t))
    for row in rows:
        print(
            f"| {row} | "
            + " | ".join(f"{tables[n].get(row, 0.0):.0f}" if row in tables[n] else "-" for n in names)
            + " |"
        )


def clevr(args: argparse.Namespace, root: Path, settings: TrainerSettings, cores: int) -> None:
    single = max(bare_loop(inclet.envs.CLEVR_ROBOT_ID, args.bare_steps) for _ in range(2))
    bound = cores * single
    print(f"CLEVR-Robot bare loop, 1 process: {single:.0f} steps/s; bound on {cores} cores: {bound:.0f} steps/s")
    table = vector_table(root / "vectors.json", "clevr_robot")
    cases = {
        f"{name}, {label}": run_config(method, args.steps, path, **extra)
        for name, method, extra in (
            ("oracle", "oracle", {}),
            ("inclet (vectors prefetched)", "inclet", {"vector_table": table}),
        )
        for path, label in (("batched", "batched"), ("subproc", "subproc (before)"))
        if path in args.paths
    }
    best: dict[str, tuple[RunState, float, dict[str, float]]] = {}
    # Alternate the paths, so that a load change on a shared machine hits all alike; keep the best of each.
    for repeat in range(args.repeats):
        for name, config in cases.items():
            result = in_process(config, root / f"{repeat}-{len(best)}", settings)
            if name not in best or result[0].steps_per_s > best[name][0].steps_per_s:
                best[name] = result
    print(f"\nPPO on CLEVR-Robot, {args.steps:,} steps per run, best of {args.repeats}:")
    for name, (state, wall, _) in best.items():
        ratio = state.steps_per_s / bound
        print(f"  {name:48s} {state.steps_per_s:6.0f} steps/s  ({ratio:.2f} x bound, wall {wall:5.1f} s)")
    if len(args.paths) == 2:
        for method in ("oracle", "inclet (vectors prefetched)"):
            new, old = best[f"{method}, batched"][0].steps_per_s, best[f"{method}, subproc (before)"][0].steps_per_s
            print(f"  {method}: batched / subproc = {new / old:.2f}x")
    oracle_runs = [n for n in ("oracle, batched", "oracle, subproc (before)") if n in best]
    print_profile("Where the time goes, oracle run", {n: best[n][2] for n in oracle_runs})


def ray_paths(args: argparse.Namespace, root: Path) -> None:
    from inclet.trainer.runs.ray_runs import RayRuns

    settings = TrainerSettings(runs_dir=root / "ray")
    runs = RayRuns(RunStore(settings.runs_dir), settings.encoder(), settings)
    try:
        start = time.perf_counter()
        ids = [runs.submit(run_config("oracle", args.steps, "batched")).id]
        runs.wait(ids)
        single_wall = time.perf_counter() - start
        single = runs.store.get(ids[0])
        runs.run_cpus = 1  # two runs at once, one CPU (one physics thread) each
        start = time.perf_counter()
        ids = [runs.submit(run_config("oracle", args.steps, "batched", seed=s)).id for s in (0, 1)]
        runs.wait(ids)
        pair_wall = time.perf_counter() - start
        pair = [runs.store.get(i) for i in ids]
    finally:
        runs.close()
    assert single is not None and all(p is not None and p.status == "SUCCEEDED" for p in pair)
    print(f"\nThrough Ray (batched): {single.steps_per_s:.0f} steps/s (wall {single_wall:.1f} s)")
    each = ", ".join(f"{p.steps_per_s:.0f}" for p in pair if p)
    together = 2 * args.steps / pair_wall
    print(f"Two runs at once on Ray, 1 CPU each: {each} steps/s; {together:.0f} steps/s together by wall")


def kitchen(args: argparse.Namespace, root: Path, settings: TrainerSettings, cores: int) -> None:
    single = bare_loop(inclet.envs.FRANKA_KITCHEN_ID, 1500)
    bound = cores * single
    print(f"\nFrankaKitchen bare loop, 1 process: {single:.0f} steps/s; bound on {cores} cores: {bound:.0f} steps/s")
    for vec_env in ("batched", "subproc"):
        config = run_config("oracle", args.kitchen_steps, vec_env, "franka_kitchen")
        state, wall, table = in_process(config, root / f"k-{vec_env}", settings)
        ratio = state.steps_per_s / bound
        print(f"  PPO, oracle, {vec_env:8s} {state.steps_per_s:6.0f} steps/s ({ratio:.2f} x bound, wall {wall:.1f} s)")
        print_profile(f"Where the time goes, kitchen, {vec_env}", {vec_env: table})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--steps", type=int, default=81_920, help="Steps per CLEVR-Robot run (whole rollouts of 2,048)."
    )
    parser.add_argument("--repeats", type=int, default=2, help="Alternating measurements of each in-process path.")
    parser.add_argument("--bare-steps", type=int, default=10_000, help="Steps of the bare physics loop.")
    parser.add_argument("--kitchen-steps", type=int, default=20_480)
    parser.add_argument(
        "--paths",
        type=lambda v: v.split(","),
        default=["batched", "subproc"],
        help="The in-process paths compared (comma-separated): batched, subproc.",
    )
    parser.add_argument("--no-ray", action="store_true")
    parser.add_argument("--no-kitchen", action="store_true")
    args = parser.parse_args()
    if not args.paths or not set(args.paths) <= {"batched", "subproc"}:
        parser.error(f"--paths: expected batched and/or subproc, got {','.join(args.paths)!r}")
    cores = reserved_cpus()
    print(f"{cores} cores, {os.cpu_count()} CPUs; batched runs step their physics on {cores} threads")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        settings = TrainerSettings(runs_dir=root / "local")
        clevr(args, root, settings, cores)
        if not args.no_ray:
            ray_paths(args, root)
        if not args.no_kitchen:
            kitchen(args, root, settings, cores)


if __name__ == "__main__":
    main()
