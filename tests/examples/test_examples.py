"""The README's snippet and every example of examples/, run as a user runs them, on a tiny budget, against the
real encoder (tiny model, real Redis), so that none can rot."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from inclet.client import TaskVectors
from tests.stack._static import ROOT

README = (ROOT / "README.md").read_text()


def run(args: list[str], url: str, cwd: Path, timeout: int = 300) -> str:
    env = {**os.environ, "INCLET_ENCODER_URL": url, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def readme_snippet() -> str:
    section = README.split("## Use it from your own code", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    return code


def test_the_readme_snippet_changes_at_most_15_lines_and_trains(tiny_encoder_url: str, tmp_path: Path) -> None:
    code = readme_snippet()
    assert 1 <= sum(line.rstrip().endswith(("# +",)) or "# + " in line for line in code.splitlines()) <= 15
    script = tmp_path / "snippet.py"
    script.write_text(code.replace("total_timesteps=100_000", "total_timesteps=256"))
    run([sys.executable, str(script)], tiny_encoder_url, tmp_path)
    vectors = TaskVectors.load(tmp_path / "task_vectors.json")
    assert len(vectors.table) == 36 and vectors.options.method == "sentence" and vectors.dim == 384
    assert (tmp_path / "policy.zip").stat().st_size > 0


def last_json(stdout: str) -> dict:
    return json.loads(stdout.strip().splitlines()[-1])


def test_the_sb3_babyai_example(tiny_encoder_url: str, tmp_path: Path) -> None:
    args = ["--steps", "2048", "--method", "llm-rp", "--eval-episodes", "4", "--out", str(tmp_path / "s.json")]
    printed = last_json(run([sys.executable, str(ROOT / "examples/sb3_babyai.py"), *args], tiny_encoder_url, tmp_path))
    assert set(printed["success"]) == {"train", "test"} and all(0 <= r <= 1 for r in printed["success"].values())
    vectors = TaskVectors.load(tmp_path / "s.vectors.json")
    assert vectors.dim == 16 and len(vectors.table) > 24  # the 24 train missions, and the held-out ones met
    assert np.isclose(np.mean([np.sum(vectors.vector(t) ** 2) for t in vectors.table]), 1.0, atol=0.5)


def test_the_cleanrl_style_clevr_example(tiny_encoder_url: str, tmp_path: Path) -> None:
    args = ["--steps", "4096", "--method", "llm-rp", "--eval-episodes", "3"]
    stdout = run([sys.executable, str(ROOT / "examples/cleanrl_clevr.py"), *args], tiny_encoder_url, tmp_path)
    assert "4096 steps" in stdout and last_json(stdout)["steps"] == 4096


def test_the_torchrl_clevr_example(tiny_encoder_url: str, tmp_path: Path) -> None:
    args = ["--steps", "2048", "--envs", "2", "--method", "llm-rp", "--eval-episodes", "2"]
    stdout = run([sys.executable, str(ROOT / "examples/torchrl_clevr.py"), *args], tiny_encoder_url, tmp_path)
    printed = last_json(stdout)
    assert printed["steps"] == 2048 and set(printed["success"]) == {"train", "test"}
