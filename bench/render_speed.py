"""Milliseconds per CLEVR-Robot frame rendered offscreen on the CPU (Mesa), per GL backend and image size.

Each backend runs in a fresh process (mujoco binds its GL backend at import). A frame is the camera of
`inclet.trainer.outputs.episodes` on a scene after a random push; the first frame (context warm-up) is timed apart:
    python bench/render_speed.py [--frames 100] [--backends egl osmesa] [--sizes 320x240 240x180]
"""

import argparse
import json
import os
import subprocess
import sys
import time


def measure(frames: int, sizes: list[str]) -> dict[str, dict[str, float]]:
    """In this process, with the MUJOCO_GL it started with."""
    import gymnasium as gym
    import numpy as np

    from inclet.trainer.outputs.episodes import _renderer

    env = gym.make("inclet/ClevrRobot-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    out = {}
    for size in sizes:
        width, height = map(int, size.split("x"))
        start = time.perf_counter()
        renderer, camera, data = _renderer(env, "clevr_robot", height, width)
        renderer.update_scene(data, camera=camera)
        renderer.render()
        first_ms = 1000 * (time.perf_counter() - start)
        spent = 0.0
        for _ in range(frames):
            env.step(int(rng.integers(env.action_space.n)))
            start = time.perf_counter()
            renderer.update_scene(data, camera=camera)
            renderer.render()
            spent += time.perf_counter() - start
        renderer.close()
        out[size] = {"first_frame_ms": round(first_ms, 1), "ms_per_frame": round(1000 * spent / frames, 2)}
    env.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--backends", nargs="+", default=["egl", "osmesa"])
    parser.add_argument("--sizes", nargs="+", default=["320x240", "240x180"])
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(args.frames, args.sizes)))
        return
    for backend in args.backends:
        env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
        command = [sys.executable, __file__, "--child", "--frames", str(args.frames), "--sizes", *args.sizes]
        done = subprocess.run(command, env=env, capture_output=True, text=True)
        if done.returncode:
            print(f"{backend}: failed: {done.stderr.strip().splitlines()[-1]}")
            continue
        for size, result in json.loads(done.stdout).items():
            print(f"{backend} {size}: {result['ms_per_frame']} ms/frame (first frame {result['first_frame_ms']} ms)")


if __name__ == "__main__":
    main()
