"""The pages in a real browser: Debian's chromium driven by Playwright (no browser download), against a real
trainer server and a real encoder on the tiny random model.

Screenshots of each step go to INCLET_WEB_SCREENSHOTS (default: a pytest temp folder, printed). With
INCLET_WEB_DOCS_SCREENSHOTS=docs/screenshots the three views' README screenshots are written there too.
"""

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import pytest

from tests.conftest import running_service

if TYPE_CHECKING:
    from playwright.sync_api import Browser, Page

CHROMIUM = os.environ.get("INCLET_CHROMIUM", "/usr/bin/chromium")
TOKEN = "pages-test-token"
EXPERIMENT = Path(__file__).parents[2] / "bench" / "results" / "clevr_grid_100k"


@pytest.fixture(scope="session")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = Path(os.environ.get("INCLET_WEB_SCREENSHOTS") or tmp_path_factory.mktemp("screenshots"))
    folder.mkdir(parents=True, exist_ok=True)
    print(f"\nscreenshots of the pages: {folder}")
    return folder


@pytest.fixture(scope="session")
def docs_screenshots() -> Path | None:
    folder = os.environ.get("INCLET_WEB_DOCS_SCREENSHOTS")
    return Path(folder) if folder else None


@pytest.fixture(scope="module")
def trainer_url(tiny_encoder_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A trainer with a token, its own runs folder, and a committed experiment folder to list."""
    experiments = tmp_path_factory.mktemp("experiments")
    shutil.copytree(EXPERIMENT, experiments / EXPERIMENT.name)
    env = {
        "INCLET_TRAINER_RUNS_DIR": str(tmp_path_factory.mktemp("runs")),
        "INCLET_TRAINER_EXPERIMENTS_DIR": str(experiments),
        "INCLET_TRAINER_ENCODER_URL": tiny_encoder_url,
        "INCLET_TRAINER_API_TOKEN": TOKEN,
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    }
    with running_service("inclet-trainer", env) as url:
        yield url


@pytest.fixture(scope="session")
def browser() -> Iterator["Browser"]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=["--no-sandbox"])
        yield browser
        browser.close()


class Console:
    """What the page said on its console (errors) and uncaught exceptions."""

    def __init__(self, page: "Page") -> None:
        self.errors: list[str] = []
        page.on("console", lambda m: m.type == "error" and self.errors.append(m.text))
        page.on("pageerror", lambda exc: self.errors.append(str(exc)))
        page.on("dialog", lambda d: (self.errors.append(f"dialog: {d.message}"), d.dismiss()))


@pytest.fixture
def page(browser: "Browser", trainer_url: str) -> Iterator["Page"]:
    """A fresh browser context (no cookie yet) on the trainer, 1000 x 760."""
    context = browser.new_context(base_url=trainer_url, viewport={"width": 1000, "height": 760})
    context.set_default_timeout(30_000)
    page = context.new_page()
    page.console = Console(page)  # type: ignore[attr-defined]
    yield page
    context.close()


def log_in(page: "Page", token: str = TOKEN) -> None:
    page.goto("/ui/login")
    page.fill("input[name=token]", token)
    page.click("#login-form button")
