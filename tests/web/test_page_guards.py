"""The pages' guards and failure pages without a browser or Ray: an in-process app over a run store."""

import json
import os
import shutil
import types
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from inclet.shared.http import service_app
from inclet.trainer.api.routes import api, health
from inclet.trainer.run.config import RunConfig
from inclet.trainer.runs.store import RunBusy, RunState, RunStore
from inclet.trainer.settings import TrainerSettings
from inclet.trainer.web import routes as web
from inclet.trainer.web import vendor
from inclet.trainer.web.auth import COOKIE, safe_next, session_value
from tests.conftest import free_port
from tests.web.conftest import EXPERIMENT

TOKEN = "guards-token"
SAME_SITE = {"origin": "http://testserver"}


def make_app(tmp_path: Path) -> FastAPI:
    settings = TrainerSettings(
        runs_dir=tmp_path / "runs",
        experiments_dir=tmp_path / "experiments",
        api_token=TOKEN,
        encoder_url=f"http://127.0.0.1:{free_port()}",  # nothing listens there
    )

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.manager = types.SimpleNamespace(store=RunStore(settings.runs_dir))  # the pages read its store
        yield

    routers = [health, api]
    app = service_app(
        title="t",
        description="d",
        lifespan=lifespan,
        settings=settings,
        routers=routers,
        own_auth_prefixes=(web.PREFIX + "/",),
    )
    web.mount(app)
    return app


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    shutil.copytree(EXPERIMENT, tmp_path / "experiments" / "grids" / EXPERIMENT.name)
    with TestClient(make_app(tmp_path)) as client:
        client.cookies.set(COOKIE, session_value(TOKEN))
        yield client


def test_without_the_cookie_pages_redirect_to_the_login_and_htmx_is_told_so(tmp_path: Path) -> None:
    with TestClient(make_app(tmp_path)) as anonymous:
        response = anonymous.get("/ui/runs", follow_redirects=False)
        assert response.status_code == 303 and response.headers["location"] == "/ui/login?next=/ui/runs"
        polled = anonymous.get("/ui/runs/table", headers={"hx-request": "true"})
        assert polled.status_code == 200 and polled.headers["hx-redirect"].startswith("/ui/login")
        assert anonymous.get("/ui/static/vendor/htmx.min.js").status_code == 200  # public files
        assert anonymous.get("/runs").status_code == 401  # the API keeps its bearer token


def test_posts_from_another_origin_do_nothing(client: TestClient) -> None:
    form = {"env": "clevr_robot", "method": "oracle", "budget": "512"}
    for headers in ({"origin": "http://attacker.example"}, {"referer": "http://attacker.example/x"}, {}):
        response = client.post("/ui/runs", data=form, headers=headers)
        assert response.status_code == 403 and "not sent from this site" in response.text
    login = client.post("/ui/login", data={"token": TOKEN}, headers={"origin": "http://attacker.example"})
    assert login.status_code == 403 and COOKIE not in login.headers.get("set-cookie", "")
    assert list((client.app.state.settings.runs_dir).iterdir()) == []


def test_a_pasted_env_declaration_is_the_runs_env_and_its_misfit_is_a_message(client: TestClient) -> None:
    form = {"env": "clevr_robot", "method": "oracle", "budget": "512"}
    declaration = {"name": "mine", "gym_id": "NoSuchLevel-v9", "tasks": [{"id": "a", "train": ["go"]}]}
    for pasted, message in ((json.dumps(declaration), "is not a registered Gymnasium id"), ("{", "declaration: not")):
        response = client.post("/ui/runs", data={**form, "declaration": pasted}, headers=SAME_SITE)
        assert response.status_code == 422 and message in response.text, response.text
    assert list((client.app.state.settings.runs_dir).iterdir()) == []


def test_login_goes_back_to_our_pages_only() -> None:
    assert safe_next("/ui/runs/abc") == "/ui/runs/abc"
    for elsewhere in ("https://attacker.example/", "//attacker.example/ui/", "/runs", None):
        assert safe_next(elsewhere) == "/ui/"


def test_a_down_encoder_is_a_message(client: TestClient) -> None:
    form = {"instruction": "Push the red ball behind the blue ball", "env": "clevr_robot", "method": "inclet"}
    fragment = client.post("/ui/encode", data=form, headers={**SAME_SITE, "hx-request": "true"})
    assert fragment.status_code == 200 and 'role="alert"' in fragment.text
    assert "Could not encode it: encoder at" in fragment.text and "unavailable" in fragment.text
    page = client.post("/ui/encode", data=form, headers=SAME_SITE)
    assert page.status_code == 422 and "<nav>" in page.text and "Traceback" not in page.text


def test_missing_things_are_404_pages(client: TestClient) -> None:
    for path in ("/ui/runs/nope", "/ui/runs/nope/watch", "/ui/nowhere", "/ui/experiments?name=../runs"):
        response = client.get(path)
        assert response.status_code == 404 and response.headers["content-type"].startswith("text/html"), path
    assert client.get("/runs/nope", headers={"Authorization": f"Bearer {TOKEN}"}).json() == {"detail": "no run 'nope'"}


def test_experiment_folders_two_levels_down(client: TestClient) -> None:
    page = client.get("/ui/runs")
    assert "grids/clevr_grid_100k" in page.text
    experiment = client.get("/ui/experiments", params={"name": "grids/clevr_grid_100k"})
    assert experiment.status_code == 200 and experiment.text.count("<tr>") == 1 + 5
    figure = client.get("/ui/experiments/figure3.png", params={"name": "grids/clevr_grid_100k"})
    assert figure.headers["content-type"] == "image/png"


def test_vendor_files_are_there_at_their_pinned_versions() -> None:
    assert vendor.missing() == [], "run `make install` (or python services/trainer/src/inclet/trainer/web/vendor.py)"


def test_vendor_files_of_other_versions_count_as_missing(tmp_path: Path) -> None:
    for name in ("htmx.min.js", "uPlot.iife.min.js"):
        (tmp_path / name).write_text("old")
    (tmp_path / "manifest.json").write_text(json.dumps({"htmx.org": "1.9.0", "uplot": "1.6.32"}))
    assert "htmx.min.js" in vendor.missing(tmp_path)


def test_a_tarball_that_is_not_the_pinned_one_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # An npm whose registry serves something else (the real npm fetches at `make install`).
    fake = tmp_path / "bin" / "npm"
    fake.parent.mkdir()
    fake.write_text(
        "#!/bin/sh\n"
        'while [ "$1" != "--pack-destination" ]; do shift; done\n'
        'printf "not htmx" > "$2/htmx.org-2.0.11.tgz"\n'
        'echo \'[{"filename": "htmx.org-2.0.11.tgz"}]\'\n'
    )
    fake.chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake.parent}:{os.environ['PATH']}")
    with pytest.raises(SystemExit, match="does not match its pinned sha512"):
        vendor.fetch(tmp_path / "vendor")
    assert not (tmp_path / "vendor" / "htmx.min.js").exists()


def test_stop_and_resume_call_the_manager_and_say_what_it_said(tmp_path: Path) -> None:
    with TestClient(make_app(tmp_path)) as client:
        client.cookies.set(COOKIE, session_value(TOKEN))
        store = client.app.state.manager.store
        run = store.create(RunConfig(env="clevr_robot", method="oracle", total_steps=512))
        store.update(run.id, status="RUNNING")

        def stop(run_id: str) -> RunState:
            return store.update(run_id, status="STOPPED", resumable=True)

        def resume(run_id: str) -> RunState:
            raise RunBusy(f"run {run_id} is being written by another process")

        client.app.state.manager.stop, client.app.state.manager.resume = stop, resume
        live = client.get(f"/ui/runs/{run.id}/live")
        assert 'id="stop"' in live.text and "every 2s" in live.text  # polled while it trains
        stopped = client.post(f"/ui/runs/{run.id}/stop", headers=SAME_SITE)
        assert "STOPPED" in stopped.text and 'id="resume"' in stopped.text and "every 2s" not in stopped.text
        busy = client.post(f"/ui/runs/{run.id}/resume", headers=SAME_SITE)
        assert busy.status_code == 200 and "being written by another process" in busy.text


def test_an_open_env_run_plays_its_own_missions_on_the_watch_page(client: TestClient) -> None:
    """An env declared without tasks (its oracle reading each mission's side): nothing to pick, the seed's own
    mission plays, rendered through the env's own frames."""
    from inclet.trainer.run.training import train
    from tests.envs.tiny_mission_env import MISSIONS, declaration

    env = declaration(tasks=[], mission_parts={"side": ["left", "right"]})
    config = RunConfig(env=env, method="oracle", total_steps=256, n_envs=2, eval_every=0, eval_episodes=2,
                       ppo={"batch_size": 64, "n_minibatches": 4, "n_epochs": 1})  # fmt: skip
    store = client.app.state.manager.store
    run_id = store.create(config).id
    assert train(store.dir(run_id), config) == "SUCCEEDED"
    page = client.get(f"/ui/runs/{run_id}/watch")
    assert page.status_code == 200 and "The env draws its own missions" in page.text and 'name="task"' not in page.text
    played = client.post(f"/ui/runs/{run_id}/watch", data={"instruction": "", "seed": "2"}, headers=SAME_SITE)
    assert played.status_code == 200 and "Scored on the env's own mission" in played.text
    assert "data:image/gif;base64," in played.text and any(m in played.text for m in sum(MISSIONS.values(), []))
