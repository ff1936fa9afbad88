"""Install time and size of the client package in a fresh venv, and what it brings (no torch).

    python bench/client_install.py [--extra gymnasium] [--out bench/results/client_install.json]

Creates a venv in a temporary folder, times `pip install ./clients/python[EXTRA]` (from the package index; pip's
cache as the machine has it), and lists the installed distributions and the venv's size.
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "ray", "mujoco", "pydantic", "fastapi", "transformers")


def size_mb(folder: Path) -> float:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file()) / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--extra", default="gymnasium", help="the extra to install with it ('' for none)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    target = f"{ROOT / 'clients/python'}[{args.extra}]" if args.extra else str(ROOT / "clients/python")
    with tempfile.TemporaryDirectory() as folder:
        venv = Path(folder) / "venv"
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
        before = size_mb(venv)
        pip = [str(venv / "bin/python"), "-m", "pip", "--disable-pip-version-check"]
        start = time.perf_counter()
        subprocess.run([*pip, "-q", "install", target], check=True)
        seconds = time.perf_counter() - start
        listed = json.loads(subprocess.run([*pip, "list", "--format", "json"], capture_output=True, check=True).stdout)
        installed = sorted(f"{d['name']}=={d['version']}" for d in listed)
        check = [str(venv / "bin/python"), "-c", "import inclet.client; print(inclet.client.__version__)"]
        version = subprocess.run(check, capture_output=True, text=True, check=True).stdout.strip()
        figures = {
            "target": f"clients/python[{args.extra}]" if args.extra else "clients/python",
            "install_s": round(seconds, 1),
            "added_mb": round(size_mb(venv) - before, 1),
            "client_version": version,
            "distributions": installed,
            "heavy": [d for d in installed if d.split("==")[0].lower() in HEAVY],
        }
    print(json.dumps(figures, indent=2))
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
