"""The README against the code and the committed results.

- The configuration table lists every setting of both services, with its real default.
- The quick start names its commands, and the API section every route.
- The results tables quote only what the committed result files hold: each row names its result folder, and every
  figure of the row is checked against that folder's `results.json`.
- The quick start's main-job figures come from `bench/results/main_job/`; every `bench/` path the README names
  exists; the table of contents links to real headings.

Adding a row to the policy results table (header `| result | env | method | steps | seeds | train | test | ...`):

1. Run the experiment into the repository, e.g. `inclet-trainer experiment --out bench/results/<folder> ...`, and
   commit the folder (at least its `results.json`; `results.md` and `figure3.png` are for readers).
2. Add one row per method you quote: `result` is the folder name in backticks; `env` is the experiment's env as
   `results.json` names it (`clevr_robot`, `franka_kitchen`); `method` starts with the method in backticks, and
   may go on with a note (`` `onehot` (train columns) ``); `steps` is the final evaluation's step count, with or
   without thousands separators; `seeds` is how many seeds finished; `train` and `test` are the final mean success
   rates rounded to two decimals. Other columns (the paper's figure) are free text and are not checked.
3. Run `pytest tests/stack/test_readme.py`.

Columns are found by their header names, so a column may be added anywhere. The vector-quality table (header
`| result | env | method | dim | 1-NN test | 1-NN novel |`) works the same way, its folders under
`bench/results/representation_quality/` (an `inclet-trainer evaluate-vectors --out` folder), each 1-NN cell
`raw / standardised`, or `raw / standardised / on 16 principal components` where the folder scored them. So
do the comparison tables (header `| result | method | seeds | train at 0.5M | ...`, one per env, its budgets
named by its `train at` / `test at` columns), each cell `mean ± half-width of the 95% interval` over seeds at the
curve's first evaluation at or past the budget.
"""

import json
import re
from pathlib import Path
from typing import Any

import pytest
from pydantic.fields import FieldInfo

from inclet.encoder.settings import EncoderSettings
from inclet.trainer.settings import TrainerSettings
from tests.stack._static import ROOT

SETTINGS = [(EncoderSettings, "INCLET_ENCODER_"), (TrainerSettings, "INCLET_TRAINER_")]
README = (ROOT / "README.md").read_text()
RESULTS = ROOT / "bench" / "results"
# A table is known by the first cells of its header row.
POLICY_HEADER = ("result", "env", "method", "steps", "seeds", "train", "test")
QUALITY_HEADER = ("result", "env", "method", "dim", "1-NN test", "1-NN novel")
# A comparison table (Figure 3, the kitchen's): mean +- the 95% interval over seeds at the budgets its
# `train at 0.5M` columns name, each read from the curve's first evaluation at or past the budget.
COMPARISON_HEADER = ("result", "method", "seeds")
BUDGET_COLUMN = re.compile(r"train at (\d*\.?\d+)M")
# The README states rates to two decimals: a cell may differ from the file's value by half a unit of the last digit.
ROUNDING = 0.005 + 1e-9


def table_rows() -> dict[str, tuple[str, str]]:
    """variable -> (default, meaning) for every row of a table whose first cell is an `INCLET_*` variable."""
    rows = {}
    for line in README.splitlines():
        match = re.match(r"^\|\s*`(INCLET_[A-Z0-9_]+)`\s*\|(.*)\|(.*)\|\s*$", line)
        if match:
            rows[match[1]] = (match[2].strip(), match[3].strip())
    return rows


def documented_default(field: FieldInfo) -> str:
    if field.default_factory is not None:
        value = field.default_factory()
        return "number of usable cores" if isinstance(value, int) else f"`{value}`"
    return "unset" if field.default is None else f"`{field.default}`"


@pytest.mark.parametrize(("settings_cls", "prefix"), SETTINGS)
def test_table_lists_every_setting(settings_cls: type, prefix: str) -> None:
    rows = table_rows()
    expected = {prefix + name.upper() for name in settings_cls.model_fields}
    documented = {name for name in rows if name.startswith(prefix)}
    assert documented == expected, f"missing: {expected - documented}, unknown: {documented - expected}"
    for name, field in settings_cls.model_fields.items():
        default, meaning = rows[prefix + name.upper()]
        assert default.startswith(documented_default(field)), (name, default, documented_default(field))
        assert meaning, name


def test_quick_start_commands() -> None:
    assert "make run" in README and "make test" in README
    assert "docker compose up" in README
    for route in ("/encode", "/healthz", "/readyz", "/info", "/metrics", "/runs", "/stop", "/logs"):
        assert route in README, route


# --- the results tables ------------------------------------------------------------------------------------


def cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Every markdown table of `text`: (header cells, body rows), the separator row left out."""
    found: list[tuple[list[str], list[list[str]]]] = []
    block: list[str] = []
    for line in [*text.splitlines(), ""]:
        if line.lstrip().startswith("|"):
            block.append(line)
            continue
        if len(block) >= 2 and re.fullmatch(r"[\s|:-]+", block[1]):
            found.append((cells(block[0]), [cells(row) for row in block[2:]]))
        block = []
    return found


def table(header: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of the one README table whose header starts with `header`, as {column name: cell}."""
    matches = [(names, rows) for names, rows in tables(README) if tuple(names[: len(header)]) == header]
    assert len(matches) == 1, f"expected one README table with header {header}, found {len(matches)}"
    names, rows = matches[0]
    assert rows, f"the table {header} has no rows"
    return by_column(names, rows)


def by_column(names: list[str], rows: list[list[str]]) -> list[dict[str, str]]:
    """A table's rows as {column name: cell}, each row as wide as the header."""
    for row in rows:
        assert len(row) == len(names), f"row {row} has {len(row)} cells, the header {len(names)}"
    return [dict(zip(names, row, strict=True)) for row in rows]


def code(cell: str) -> str:
    """The first `backticked` name of a cell (a folder, a method)."""
    match = re.search(r"`([^`]+)`", cell)
    assert match, f"no `name` in cell {cell!r}"
    return match[1]


def rate(cell: str) -> float:
    assert re.fullmatch(r"\d?\.\d\d", cell), f"a rate is written with two decimals: {cell!r}"
    return float(cell)


def read(path: Path) -> dict[str, Any]:
    assert path.is_file(), f"{path.relative_to(ROOT)} is not committed"
    return json.loads(path.read_text())


def policy_rows() -> list[dict[str, str]]:
    return table(POLICY_HEADER)


def row_id(row: dict[str, str]) -> str:
    return f"{code(row['result'])}:{code(row['method'])}"


@pytest.mark.parametrize("row", policy_rows(), ids=row_id)
def test_results_table_matches_committed_results(row: dict[str, str]) -> None:
    folder, method = code(row["result"]), code(row["method"])
    results = read(RESULTS / folder / "results.json")
    env = results["experiment"]["env"]  # a built-in env's name, or a declared env's declaration
    assert row["env"] == (env["name"] if isinstance(env, dict) else env), (folder, row["env"])
    assert method in results["methods"], f"{folder} has no {method!r}; it has {sorted(results['methods'])}"
    final = results["methods"][method]["final"]
    assert int(row["steps"].replace(",", "")) == final["steps"], (folder, method, row["steps"], final["steps"])
    assert int(row["seeds"]) == final["train"]["n"] == final["test"]["n"], (folder, method, row["seeds"])
    for split in ("train", "test"):
        mean = final[split]["mean"]
        assert abs(rate(row[split]) - mean) <= ROUNDING, f"{folder} {method} {split}: README {row[split]}, file {mean}"


def test_results_table_rows_are_distinct() -> None:
    keys = [(code(row["result"]), code(row["method"]), row["method"]) for row in policy_rows()]
    assert len(keys) == len(set(keys)), "a result is quoted twice"


def quality_rows() -> list[dict[str, str]]:
    return table(QUALITY_HEADER)


def scalings(cell: str) -> dict[str, float]:
    """`raw / standardised`, or `raw / standardised / on 16 principal components`, by scaling."""
    parts = [rate(part.strip()) for part in cell.split("/")]
    assert len(parts) in (2, 3), f"{cell!r}: expected 'raw / standardised' or 'raw / standardised / components'"
    return dict(zip(("raw", "standardised", "components"), parts, strict=False))


def quality_id(row: dict[str, str]) -> str:
    return f"{code(row['result'])}:{row['env']}:{code(row['method'])}"


@pytest.mark.parametrize("row", quality_rows(), ids=quality_id)
def test_quality_table_matches_committed_results(row: dict[str, str]) -> None:
    folder, method = code(row["result"]), code(row["method"])
    results = read(RESULTS / "representation_quality" / folder / "results.json")
    assert row["env"] in results["envs"], f"{folder} did not score {row['env']}"
    entry = results["envs"][row["env"]]["methods"].get(method)
    assert entry is not None, f"{folder} has no {method!r} on {row['env']}"
    assert int(row["dim"]) == entry["dim"], (folder, method, row["dim"], entry["dim"])
    for column, key in (("1-NN test", "1nn_test"), ("1-NN novel", "1nn_novel")):
        for scaling, shown in scalings(row[column]).items():
            assert scaling in entry, f"{folder} {method}: not scored on principal components"
            value = entry[scaling][key]
            assert abs(shown - value) <= ROUNDING, f"{folder} {method} {column} {scaling}: README {shown}, file {value}"


def comparison_rows() -> list[dict[str, str]]:
    """The rows of every comparison table, each with its table's columns."""
    found = []
    for names, rows in tables(README):
        if tuple(names[:3]) == COMPARISON_HEADER and BUDGET_COLUMN.fullmatch(names[3]):
            found += by_column(names, rows)
    assert found, "the README has no comparison table"
    return found


def budgets(row: dict[str, str]) -> dict[str, int]:
    """label -> steps for each budget the row's table has columns for (`0.5M` -> 500,000)."""
    labels = [match[1] for column in row if (match := BUDGET_COLUMN.fullmatch(column))]
    return {f"{label}M": round(float(label) * 1_000_000) for label in labels}


def test_comparison_budgets_are_read_from_the_header() -> None:
    row = {"result": "", "train at 0.5M": "", "test at 0.5M": "", "train at 1M": "", "the paper, 4.5M": ""}
    assert budgets(row) == {"0.5M": 500_000, "1M": 1_000_000}


def mean_and_interval(cell: str) -> tuple[float, float | None]:
    """`.85 ± .10` (mean ± the 95% interval's half-width), or `.85` where one seed gives no interval."""
    mean, _, interval = (part.strip() for part in cell.partition("±"))
    return rate(mean), rate(interval) if interval else None


@pytest.mark.parametrize("row", comparison_rows(), ids=row_id)
def test_comparison_tables_match_committed_results(row: dict[str, str]) -> None:
    folder, method = code(row["result"]), code(row["method"])
    entry = read(RESULTS / folder / "results.json")["methods"][method]
    assert int(row["seeds"]) == len(entry["seeds"]), (folder, method, row["seeds"])
    for label, budget in budgets(row).items():
        point = next((p for p in entry["curve"] if p["steps"] >= budget), None)
        assert point is not None, f"{folder} {method} has no evaluation at {budget:,} steps"
        for split in ("train", "test"):
            shown, interval = mean_and_interval(row[f"{split} at {label}"])
            stat = point[split]
            assert abs(shown - stat["mean"]) <= ROUNDING, (folder, method, label, split, shown, stat["mean"])
            if stat["ci95"] is None:
                assert interval is None, (folder, method, label, split, "one seed has no interval")
            else:
                assert interval is not None and abs(interval - stat["ci95"]) <= ROUNDING, (
                    folder, method, label, split, interval, stat["ci95"])  # fmt: skip


# --- figures and pointers elsewhere --------------------------------------------------------------------------


def section(title: str) -> str:
    """The README's text from the heading `## title` to the next `## ` heading."""
    match = re.search(rf"(?ms)^## {re.escape(title)}\n(.*?)(?=^## |\Z)", README)
    assert match, f"no section {title!r}"
    return match[1]


def test_quick_start_figures_come_from_the_main_job_files() -> None:
    record = "\n".join(path.read_text() for path in sorted((RESULTS / "main_job").glob("*.txt")))
    assert record, "no main job record in bench/results/main_job/"
    text = section("Quick start")
    # success rates as the report prints them (57.5%) and timings in seconds (694 s)
    figures = re.findall(r"\d+\.\d%", text) + re.findall(r"\b\d+ s\b", text)
    assert figures, "the quick start states no timing or success figure"
    for figure in figures:
        assert figure in record, f"the quick start's {figure!r} is in no file of bench/results/main_job/"


def test_bench_paths_exist() -> None:
    named = {path.rstrip(".,;:)") for path in re.findall(r"bench/[\w./<>-]*", README)}
    for path in sorted(named):
        if "<" in path:  # a pattern such as bench/<script>
            continue
        assert (ROOT / path).exists(), f"the README names {path}, which does not exist"
    for row in table(("`bench/` script", "latest headline", "history")):
        for script in re.findall(r"`([\w.]+\.py)`", row["`bench/` script"]):
            assert (ROOT / "bench" / script).is_file(), script
        assert (ROOT / "bench" / code(row["history"])).is_file(), row["history"]


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped but hyphens, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_table_of_contents_links_to_headings() -> None:
    anchors = {slug(line.lstrip("#")) for line in README.splitlines() if re.match(r"^#{1,6} ", line)}
    links = re.findall(r"\]\(#([^)]+)\)", README)
    assert links, "no table of contents"
    for link in links:
        assert link in anchors, f"#{link} is no heading's anchor"
    contents = section("Contents")
    for line in README.splitlines():
        if line.startswith("## ") and line[3:] != "Contents":
            assert f"(#{slug(line[3:])})" in contents, f"the contents leave out {line!r}"
