"""The README and the pages of docs/ against the code and the committed results.

- The README is a guide: at most 25,000 characters, no dates, each rate pair stated once; the history of choices
  lives in CHANGELOG.md.
- `docs/configuration.md` lists every setting of both services with its real default, and every run setting.
- The quick start names its commands, and the API section every route.
- The results tables (the README's one, and those of `docs/results.md`) quote only what the committed result
  files hold: each row names its result folder, and every figure of the row is checked against that folder's
  `results.json`.
- The quick start's main-job figures come from `bench/results/main_job/`; every `bench/` path the guide and the
  docs name exists; the table of contents and every relative link between the README and docs/ resolve.

Adding a row to a policy results table (header `| result | env | method | steps | seeds | train | test | ...`):

1. Run the experiment into the repository, e.g. `inclet-trainer experiment --out bench/results/<folder> ...`, and
   commit the folder (at least its `results.json`; `results.md` and `figure3.png` are for readers).
2. Add one row per method you quote: `result` is the folder name in backticks; `env` is the experiment's env as
   `results.json` names it (`clevr_robot`, `franka_kitchen`); `method` starts with the method in backticks, and
   may go on with a note (`` `onehot` (train columns) ``); `steps` is the final evaluation's step count, with or
   without thousands separators; `seeds` is how many seeds finished; `train` and `test` are the final mean success
   rates rounded to two decimals. Other columns (the paper's figure) are free text and are not checked.
3. Run `pytest tests/stack/test_readme.py`.

The README holds one such table, with the key rows; `docs/results.md` holds the rest. Columns are found by their
header names, so a column may be added anywhere. The vector-quality table of `docs/results.md` (header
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
from pydantic import BaseModel
from pydantic.fields import FieldInfo

from inclet.encoder.settings import EncoderSettings
from inclet.trainer.run.config import RunConfig
from inclet.trainer.settings import TrainerSettings
from tests.stack._static import ROOT

SETTINGS = [(EncoderSettings, "INCLET_ENCODER_"), (TrainerSettings, "INCLET_TRAINER_")]
README_PATH = ROOT / "README.md"
README = README_PATH.read_text()
DOCS = ROOT / "docs"
# The guide and every page it leads to, by path relative to the root.
PAGES: dict[str, str] = {
    path.relative_to(ROOT).as_posix(): path.read_text()
    for path in [README_PATH, *sorted(DOCS.glob("*.md")), ROOT / "CONTRIBUTING.md", ROOT / "CHANGELOG.md"]
}
CONFIGURATION = "docs/configuration.md"
RESULTS_PAGE = "docs/results.md"
RESULTS = ROOT / "bench" / "results"
README_LIMIT = 25_000
# A table is known by the first cells of its header row.
POLICY_HEADER = ("result", "env", "method", "steps", "seeds", "train", "test")
QUALITY_HEADER = ("result", "env", "method", "dim", "1-NN test", "1-NN novel")
RUN_SETTINGS_HEADER = ("setting", "default", "meaning")
BENCH_HEADER = ("`bench/` script", "latest headline", "history")
# A comparison table (Figure 3, the kitchen's): mean +- the 95% interval over seeds at the budgets its
# `train at 0.5M` columns name, each read from the curve's first evaluation at or past the budget.
COMPARISON_HEADER = ("result", "method", "seeds")
BUDGET_COLUMN = re.compile(r"train at (\d*\.?\d+)M")
# The docs state rates to two decimals: a cell may differ from the file's value by half a unit of the last digit.
ROUNDING = 0.005 + 1e-9
# The jargon the guide uses, each defined in the glossary under a heading of its own.
GLOSSARY_TERMS = (
    "1-NN",
    "Copy bias",
    "Fallbacks",
    "Grounded demos",
    "ICL",
    "Nearest centroid",
    "One-hot",
    "Oracle",
    "Principal components",
    "Random projection",
    "Read",
    "Silhouette",
    "TALAR",
)


def prose(text: str) -> list[str]:
    """The lines of `text` outside fenced code blocks."""
    lines, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


# --- the guide ----------------------------------------------------------------------------------------------


def test_readme_is_at_most_25000_characters() -> None:
    assert len(README) <= README_LIMIT, f"README.md has {len(README):,} characters; the guide's limit is 25,000"


def test_readme_has_no_dates() -> None:
    dates = re.findall(r"\b20\d\d-\d\d-\d\d\b", README)
    assert not dates, f"the README dates things ({dates}); the history belongs in CHANGELOG.md"


def test_readme_states_each_rate_pair_once() -> None:
    """A `train / test` pair such as `.95 / .96` is a fact: the guide's text states it once (tables aside)."""
    pairs: dict[str, int] = {}
    for line in prose(README):
        if not line.lstrip().startswith("|"):
            for pair in re.findall(r"(?<![\d.])\d?\.\d\d / \d?\.\d\d(?!\d|\.\d)", line):
                pairs[pair] = pairs.get(pair, 0) + 1
    repeated = {pair: n for pair, n in pairs.items() if n > 1}
    assert not repeated, f"stated more than once in the README: {repeated}"


def test_glossary_defines_the_jargon() -> None:
    glossary = PAGES["docs/glossary.md"]
    headings = {line[4:].strip() for line in glossary.splitlines() if line.startswith("### ")}
    missing = [term for term in GLOSSARY_TERMS if term not in headings]
    assert not missing, f"docs/glossary.md defines no {missing}"
    assert "](docs/glossary.md" in README, "the README does not link the glossary"


def test_packaging_files_exist() -> None:
    for name in ("LICENSE", "CHANGELOG.md", "CONTRIBUTING.md"):
        assert (ROOT / name).is_file(), f"no {name}"
        assert (ROOT / name).read_text().strip(), f"{name} is empty"


# --- the settings tables ------------------------------------------------------------------------------------


def table_rows(text: str) -> dict[str, tuple[str, str]]:
    """variable -> (default, meaning) for every row of a table whose first cell is an `INCLET_*` variable."""
    rows = {}
    for line in text.splitlines():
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
def test_configuration_lists_every_setting(settings_cls: type, prefix: str) -> None:
    rows = table_rows(PAGES[CONFIGURATION])
    expected = {prefix + name.upper() for name in settings_cls.model_fields}
    documented = {name for name in rows if name.startswith(prefix)}
    assert documented == expected, f"missing: {expected - documented}, unknown: {documented - expected}"
    for name, field in settings_cls.model_fields.items():
        default, meaning = rows[prefix + name.upper()]
        assert default.startswith(documented_default(field)), (name, default, documented_default(field))
        assert meaning, name


def test_settings_tables_live_in_one_place() -> None:
    elsewhere = [page for page, text in PAGES.items() if page != CONFIGURATION and table_rows(text)]
    assert not elsewhere, f"settings tables outside {CONFIGURATION}: {elsewhere}"


def run_config_fields() -> set[str]:
    """Every run setting: `RunConfig`'s fields, `ppo.*` and `encoder.*` for its two nested models."""
    names = set()
    for name, field in RunConfig.model_fields.items():
        nested = field.annotation
        if isinstance(nested, type) and issubclass(nested, BaseModel):
            names |= {f"{name}.{sub}" for sub in nested.model_fields}
        else:
            names.add(name)
    return names


def test_configuration_lists_every_run_setting() -> None:
    documented = set()
    for row in table(CONFIGURATION, RUN_SETTINGS_HEADER):
        names = re.findall(r"`([\w.]+)`", row["setting"])
        assert names, f"a run-settings row names no setting: {row}"
        documented |= set(names)
    expected = run_config_fields()
    assert documented == expected, f"missing: {expected - documented}, unknown: {documented - expected}"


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


def tables_with(page: str, header: tuple[str, ...]) -> list[tuple[list[str], list[list[str]]]]:
    return [(names, rows) for names, rows in tables(PAGES[page]) if tuple(names[: len(header)]) == header]


def table(page: str, header: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of the one table of `page` whose header starts with `header`, as {column name: cell}."""
    matches = tables_with(page, header)
    assert len(matches) == 1, f"expected one table with header {header} in {page}, found {len(matches)}"
    names, rows = matches[0]
    assert rows, f"the table {header} of {page} has no rows"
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


def policy_rows() -> list[tuple[str, dict[str, str]]]:
    """(page, row) for every row of the README's results table and of the policy tables of docs/."""
    found = [("README.md", row) for row in table("README.md", POLICY_HEADER)]
    for page in PAGES:
        if page != "README.md":
            for names, rows in tables_with(page, POLICY_HEADER):
                found += [(page, row) for row in by_column(names, rows)]
    return found


def row_id(row: dict[str, str]) -> str:
    return f"{code(row['result'])}:{code(row['method'])}"


def test_results_tables_live_in_the_readme_and_the_results_page() -> None:
    pages = {page for page, _ in policy_rows()}
    assert pages == {"README.md", RESULTS_PAGE}, f"policy results tables in {sorted(pages)}"


@pytest.mark.parametrize(("page", "row"), policy_rows(), ids=lambda v: row_id(v) if isinstance(v, dict) else v)
def test_results_tables_match_committed_results(page: str, row: dict[str, str]) -> None:
    folder, method = code(row["result"]), code(row["method"])
    results = read(RESULTS / folder / "results.json")
    env = results["experiment"]["env"]  # a built-in env's name, or a declared env's declaration
    assert row["env"] == (env["name"] if isinstance(env, dict) else env), (page, folder, row["env"])
    assert method in results["methods"], f"{folder} has no {method!r}; it has {sorted(results['methods'])}"
    final = results["methods"][method]["final"]
    assert int(row["steps"].replace(",", "")) == final["steps"], (page, folder, method, row["steps"], final["steps"])
    assert int(row["seeds"]) == final["train"]["n"] == final["test"]["n"], (page, folder, method, row["seeds"])
    for split in ("train", "test"):
        mean = final[split]["mean"]
        assert abs(rate(row[split]) - mean) <= ROUNDING, f"{page} {folder} {method} {split}: {row[split]}, file {mean}"


def test_results_rows_are_distinct() -> None:
    """A result is quoted once: in the README's table or in docs/results.md, not in both, and once there."""
    keys = [(code(row["result"]), code(row["method"])) for _, row in policy_rows()]
    repeated = {key for key in keys if keys.count(key) > 1}
    assert not repeated, f"quoted twice: {sorted(repeated)}"


def quality_rows() -> list[dict[str, str]]:
    return table(RESULTS_PAGE, QUALITY_HEADER)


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
            assert abs(shown - value) <= ROUNDING, f"{folder} {method} {column} {scaling}: shown {shown}, file {value}"


def comparison_rows() -> list[dict[str, str]]:
    """The rows of every comparison table of the docs, each with its table's columns."""
    found = []
    for text in PAGES.values():
        for names, rows in tables(text):
            if tuple(names[:3]) == COMPARISON_HEADER and BUDGET_COLUMN.fullmatch(names[3]):
                found += by_column(names, rows)
    assert found, "the docs have no comparison table"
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


@pytest.mark.parametrize("page", [page for page in PAGES if page != "CHANGELOG.md"])
def test_bench_paths_exist(page: str) -> None:
    named = {path.rstrip(".,;:)") for path in re.findall(r"(?<!\w)bench/[\w./<>*-]*", PAGES[page])}
    for path in sorted(named):
        if "<" in path or "*" in path:  # a pattern such as bench/<script>
            continue
        assert (ROOT / path).exists(), f"{page} names {path}, which does not exist"


def test_bench_table_names_real_scripts() -> None:
    for row in table("docs/benchmarks.md", BENCH_HEADER):
        for script in re.findall(r"`([\w.]+\.py)`", row[BENCH_HEADER[0]]):
            assert (ROOT / "bench" / script).is_file(), script
        for history in re.findall(r"`([\w.]+\.md)`", row["history"]):
            assert (ROOT / "bench" / history).is_file(), history


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped but hyphens, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def headings(text: str) -> list[str]:
    return [line.lstrip("#").strip() for line in prose(text) if re.match(r"^#{1,6} ", line)]


def anchors(text: str) -> set[str]:
    return {slug(heading) for heading in headings(text)}


def test_table_of_contents_links_to_headings() -> None:
    links = re.findall(r"\]\(#([^)]+)\)", README)
    assert links, "no table of contents"
    for link in links:
        assert link in anchors(README), f"#{link} is no heading's anchor"
    contents = section("Contents")
    for line in prose(README):
        if line.startswith("## ") and line[3:] != "Contents":
            assert f"(#{slug(line[3:])})" in contents, f"the contents leave out {line!r}"


def relative_links(text: str) -> list[str]:
    """The targets of the markdown links of `text` that are not web addresses."""
    targets = re.findall(r"\]\(([^)\s]+)\)", "\n".join(prose(text)))
    return [t for t in targets if not re.match(r"[a-z]+:", t)]


@pytest.mark.parametrize("page", list(PAGES))
def test_relative_links_resolve(page: str) -> None:
    """Every link between the README, docs/ and the root's files points at a file, and at a heading in it."""
    base = (ROOT / page).parent
    for target in relative_links(PAGES[page]):
        path, _, anchor = target.partition("#")
        file = (base / path).resolve() if path else ROOT / page
        assert file.exists(), f"{page} links {target}, and {file.relative_to(ROOT)} does not exist"
        if anchor and file.suffix == ".md":
            assert anchor in anchors(file.read_text()), f"{page} links {target}: no such heading in {file.name}"


def test_the_readme_leads_to_every_page_of_docs() -> None:
    linked = {(ROOT / t.partition("#")[0]).resolve() for t in relative_links(README)}
    unlinked = [p.name for p in sorted(DOCS.glob("*.md")) if p.resolve() not in linked]
    assert not unlinked, f"the README links no {unlinked}"
