"""The committed results the main job's report shows beside its own policy, at the nearest budget."""

from pathlib import Path

from inclet.trainer.report import Reference

# A checkout's bench/results (an installed package has none, and its report then stands alone).
RESULTS_DIR = Path(__file__).resolve().parents[6] / "bench" / "results"
# label, experiment folder, method, date measured: the policies shown beside the main job's, at the nearest
# budget (each folder's results.json records the grid, and with it the command).
MAIN_REFERENCES = (
    ("oracle (ground-truth goal, same defaults)", "clevr_oracle_batched_500k", "oracle", "2026-12-16"),
    ("inclet (the paper's definition, same defaults)", "clevr_inclet_1m_unit", "inclet", "2026-12-15"),
)


def main_references(method: str) -> list[Reference]:
    """The committed references beside a main job on `method` (its own method left out), those found."""
    found = []
    for label, folder, ref_method, date in MAIN_REFERENCES:
        path = RESULTS_DIR / folder / "results.json"
        if ref_method != method and path.exists():
            found.append(Reference.from_experiment(path, ref_method, label, date))
    return found
