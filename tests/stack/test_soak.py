"""The soak and chaos bench's 3-minute version (`bench/soak.py --minutes 3 --model tiny-random`), so that the bench
cannot rot: every fault on its schedule, then nothing lost, corrupt or changed. The 30-minute run with SmolLM2
is `bench/soak.md`'s."""

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_the_short_soak_loses_nothing_and_resumed_runs_equal_their_twins(tmp_path: Path) -> None:
    out = tmp_path / "soak"
    command = [sys.executable, "bench/soak.py", "--minutes", "3", "--model", "tiny-random", "--out", str(out)]
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=1500)
    assert (out / "summary.json").exists(), done.stdout[-4000:] + done.stderr[-4000:]
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["faults"]) == 7 and len(summary["fault_kinds"]) == 6, summary["faults"]
    assert summary["runs_finished"] == len(summary["runs"]) == 6, summary["runs"]
    requests = summary["requests"]
    assert requests["total"] > 100 and requests["answered"] == requests["total"], requests["unanswered"]
    assert requests["server_errors"] == 0
    assert summary["integrity"]["corrupt"] == [] and summary["integrity"]["checkpoints"] > 0
    assert summary["twins_equal"] == 6, summary["twins"]
    assert any(t["resumed"] for t in summary["twins"].values()), summary["twins"]  # a fault interrupted a run
    assert (out / "memory.png").stat().st_size > 0
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
