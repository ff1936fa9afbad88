"""The client package is light (no torch, Ray, MuJoCo or pydantic) and its API reference builds from its
docstrings."""

import html
import subprocess
import sys
import tomllib
from pathlib import Path
from types import FunctionType

import inclet.client
from tests.stack._static import ROOT

PROJECT = tomllib.loads((ROOT / "clients/python/pyproject.toml").read_text())["project"]
HEAVY = ("torch", "ray", "mujoco", "pydantic", "fastapi", "transformers", "stable_baselines3")


def test_it_depends_on_httpx_and_numpy_and_gymnasium_only_as_an_extra() -> None:
    names = [r.split(">")[0].split("=")[0].split("[")[0] for r in PROJECT["dependencies"]]
    assert names == ["httpx", "numpy"]
    assert list(PROJECT["optional-dependencies"]) == ["gymnasium"]
    assert PROJECT["version"] == inclet.client.__version__


def test_importing_it_wrapper_included_loads_nothing_heavy() -> None:
    probe = "import sys, inclet.client; inclet.client.with_task_vectors; print(' '.join(sorted(sys.modules)))"
    loaded = set(
        subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
    )
    assert "inclet.client.wrappers" in loaded and "gymnasium" in loaded
    assert not [name for name in HEAVY if name in loaded]


def test_the_api_reference_builds_from_the_docstrings(tmp_path: Path) -> None:
    pdoc = Path(sys.executable).parent / "pdoc"
    subprocess.run([str(pdoc), "--docformat", "google", "-o", str(tmp_path), "inclet.client"], check=True)
    page = (tmp_path / "inclet" / "client.html").read_text()
    for name in inclet.client.__all__:  # each public name with its docstring's opening words
        assert f'id="{name}"' in page, name
        doc = getattr(inclet.client, name).__doc__
        if isinstance(getattr(inclet.client, name), type | FunctionType):
            assert html.escape(doc.split()[0]) in page, name
    assert "closed catalogue" in page and "Retry-After" in page
