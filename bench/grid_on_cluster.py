"""A grid's wall time on a Ray cluster of several nodes against one node with the same CPUs, through the product's
own `inclet-trainer experiment`, and the node each run trained on.

Two configurations, each a fresh Ray on this machine, the same grid (methods x seeds x steps, no encoder needed):
- a cluster of `--nodes` nodes of `--node-cpus` CPUs each (`ray.cluster_utils.Cluster`, as the tests' cluster),
  joined through `INCLET_TRAINER_RAY_ADDRESS`;
- the trainer's own local Ray, given the same CPUs in one node.
Both use the same cores, so their walls differ only by what spreading the runs over nodes costs; with that cost
measured, a grid's wall on N real machines is its rounds (runs over CPUs, one CPU a run) times a run's time.

    .venv/bin/python bench/grid_on_cluster.py                 # 2 nodes x 1 CPU, 4 runs of 102,400: ~8 min
    .venv/bin/python bench/grid_on_cluster.py --out bench/results/grid_on_cluster
"""

import argparse
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TRAINER = Path(sys.executable).with_name("inclet-trainer")
# The first line of a run's train.log: "run <id> on <ip> (Ray node <node id>) (pid <pid>): {...}".
NODE = re.compile(r"run \S+ on \S+ \(Ray node (\w+)\)")


@contextmanager
def cluster(nodes: int, node_cpus: int) -> Iterator[str]:
    """A Ray cluster of `nodes` nodes on this machine; yields its address."""
    from ray.cluster_utils import Cluster

    node = {"num_cpus": node_cpus, "object_store_memory": 100 * 2**20}
    ray_cluster = Cluster(initialize_head=True, connect=False, head_node_args={**node, "include_dashboard": False})
    for _ in range(nodes - 1):
        ray_cluster.add_node(**node)
    ray_cluster.wait_for_nodes()
    try:
        yield ray_cluster.address
    finally:
        ray_cluster.shutdown()


def run_grid(out: Path, args: argparse.Namespace, env: dict[str, str]) -> dict[str, Any]:
    """`inclet-trainer experiment` on the grid into `out`: its wall, and each run's minutes and node."""
    command = [
        str(TRAINER),
        "experiment",
        "--out",
        str(out),
        "--methods",
        args.methods,
        "--seeds",
        args.seeds,
        "--steps",
        str(args.steps),
    ]
    start = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    runs = {}
    for folder in sorted((out / "runs").iterdir()):
        first = (folder / "train.log").read_text().splitlines()[0]
        status = json.loads((folder / "status.json").read_text())
        match = NODE.search(first)
        runs[folder.name] = {
            "node": match.group(1)[:8] if match else "?",
            "steps_per_s": round(status.get("steps_per_s", 0.0)),
        }
    return {"wall_s": round(wall, 1), "runs": runs}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=2)
    parser.add_argument("--node-cpus", type=int, default=1)
    parser.add_argument("--methods", default="oracle,onehot")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=102_400)
    parser.add_argument("--out", type=Path, help="Where to write result.json (the run folders are not kept).")
    args = parser.parse_args()
    cpus = args.nodes * args.node_cpus
    runs = len(args.methods.split(",")) * len(args.seeds.split(","))
    base = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "INCLET_TRAINER_RAY_ADDRESS")}
    result: dict[str, Any] = {"grid": vars(args) | {"out": None, "runs": runs, "rounds": math.ceil(runs / cpus)}}
    with tempfile.TemporaryDirectory(prefix="grid-on-cluster-") as tmp:
        root = Path(tmp)
        with cluster(args.nodes, args.node_cpus) as address:
            env = base | {"INCLET_TRAINER_RAY_ADDRESS": address, "INCLET_TRAINER_RUNS_DIR": str(root / "c-runs")}
            result["cluster"] = run_grid(root / "cluster", args, env)
        env = base | {"INCLET_TRAINER_RUNS_DIR": str(root / "l-runs"), "INCLET_TRAINER_RAY_CPUS": str(cpus)}
        result["one_node"] = run_grid(root / "one_node", args, env)
    for name in ("cluster", "one_node"):
        part = result[name]
        nodes = sorted({r["node"] for r in part["runs"].values()})
        print(f"{name}: wall {part['wall_s']:.0f} s, runs on {len(nodes)} node(s)")
        for run, info in part["runs"].items():
            print(f"  {run}: node {info['node']}, {info['steps_per_s']} steps/s")
    ratio = result["cluster"]["wall_s"] / result["one_node"]["wall_s"]
    result["cluster_over_one_node"] = round(ratio, 3)
    print(f"cluster / one node wall: {ratio:.3f}")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "result.json").write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
