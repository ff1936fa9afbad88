"""The three views in a real browser: try an instruction, follow a run started from the form as it trains and
watch its policy play; the token flow and the escaping of instructions."""

import io
import json
import time
from pathlib import Path

import httpx
from playwright.sync_api import expect

from tests.web.conftest import TOKEN, log_in

# A few thousand steps: rollouts of 512 over 2 envs, an evaluation every rollout, small evaluations.
SMALL = {
    "n_envs": 2,
    "ppo": {"batch_size": 64, "n_minibatches": 8},
    "eval_every": 512,
    "eval_episodes": 4,
    "checkpoint_every": 512,
}
BUDGET = 1536  # evaluations at 0, 512, 1024 and 1536 steps


def shot(page, folder: Path, name: str, docs: Path | None = None, part: str | None = None) -> None:
    page.screenshot(path=str(folder / f"{name}.png"), full_page=True)
    if docs is not None:  # the README's: the view's `part` (else what is in view), in 128 colours
        from PIL import Image

        docs.mkdir(parents=True, exist_ok=True)
        png = page.locator(part).screenshot() if part else page.screenshot()
        Image.open(io.BytesIO(png)).convert("RGB").quantize(colors=128).save(docs / f"{name}.png", optimize=True)


def test_token_flow(page, trainer_url: str, screenshots: Path) -> None:
    page.goto("/ui/runs")
    assert page.url.endswith("/ui/login?next=/ui/runs")
    page.fill("input[name=token]", "not-the-token")
    with page.expect_response(lambda r: r.url.endswith("/ui/login")) as refused:
        page.click("#login-form button")
    assert refused.value.status == 403 and page.get_by_role("alert").inner_text() == "Wrong token."
    assert not page.context.cookies()
    shot(page, screenshots, "login-refused")

    page.fill("input[name=token]", TOKEN)
    page.click("#login-form button")
    page.wait_for_url("**/ui/runs")
    (cookie,) = page.context.cookies()
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and cookie["value"] != TOKEN
    page.goto("/ui/encode")  # the cookie is kept: no second login
    assert page.url.endswith("/ui/encode")
    # The cookie opens the pages, not the JSON API, which still wants the bearer token.
    assert page.request.get("/runs").status == 401

    # A cross-site form post carrying the cookie does nothing; the same post from the page works.
    forged = {"env": "clevr_robot", "method": "oracle", "budget": "512"}
    cookies = {cookie["name"]: cookie["value"]}
    for headers in ({"origin": "http://attacker.example"}, {}):
        response = httpx.post(f"{trainer_url}/ui/runs", data=forged, cookies=cookies, headers=headers)
        assert response.status_code == 403, response.text
    assert httpx.get(f"{trainer_url}/runs", headers={"Authorization": f"Bearer {TOKEN}"}).json() == []

    page.click("#logout")
    page.wait_for_url("**/ui/login")
    assert not page.context.cookies()
    page.goto("/ui/runs")
    assert "/ui/login" in page.url


def test_missing_run_is_a_404_page(page) -> None:
    log_in(page)
    response = page.goto("/ui/runs/no-such-run")
    assert response.status == 404 and "There is no run 'no-such-run'." in page.get_by_role("alert").inner_text()


def test_encode_shows_demos_map_and_neighbours(page, screenshots: Path, docs_screenshots: Path | None) -> None:
    log_in(page)
    page.wait_for_url("**/ui/")
    page.fill("textarea[name=instruction]", "Switch the light on please")
    page.select_option("select[name=env]", "franka_kitchen")
    page.select_option("select[name=method]", "inclet")
    page.click("#encode-form button[type=submit]")
    page.wait_for_selector("#encoded")
    assert page.locator(".demos li").count() == 5
    assert "parsed" in page.locator(".counts").inner_text()
    assert "computed now" in page.inner_text("#encoded") or "from the cache" in page.inner_text("#encoded")
    shot(page, screenshots, "encode-demos")
    page.wait_for_selector("#neighbours", timeout=180_000)  # the 40 train vectors, once
    assert page.locator("circle.train-point").count() == 40
    assert page.locator("#new-point").count() == 1
    assert page.locator("#neighbours tr").count() == 1 + 5
    assert page.inner_text("#vote") in ("bottom_burner", "kettle", "light_switch", "slide_cabinet")
    shot(page, screenshots, "encode", docs_screenshots, "#result")
    assert page.console.errors == []


def test_instructions_are_shown_as_text(page, screenshots: Path) -> None:
    log_in(page)
    page.wait_for_url("**/ui/")
    text = "<script>alert(1)</script> <img src=x onerror=alert(2)> <b>bold</b>"
    page.fill("textarea[name=instruction]", text)
    page.select_option("select[name=env]", "franka_kitchen")
    page.select_option("select[name=method]", "llm")  # no demos: the quickest
    page.click("#encode-form button[type=submit]")
    page.wait_for_selector("#neighbours", timeout=180_000)
    assert page.inner_text("h2.instruction") == text
    assert page.locator("#result script, #result img, #result b").count() == 0
    assert page.locator("#new-point title").inner_html() == text.replace("&", "&amp;").replace("<", "&lt;").replace(
        ">", "&gt;"
    )
    shot(page, screenshots, "escaped")
    assert page.console.errors == []  # no alert ran, nothing failed


def test_a_run_started_from_the_form_trains_live_and_plays(
    page, screenshots: Path, docs_screenshots: Path | None
) -> None:
    log_in(page)
    page.goto("/ui/runs")
    page.select_option("#start-form select[name=method]", "oracle")
    page.fill("#start-form input[name=budget]", str(BUDGET))
    page.fill("#start-form textarea[name=overrides]", json.dumps({**SMALL, "n_envs": 7}))
    page.click("#start-form button[type=submit]")
    assert "must divide the rollout size" in page.get_by_role("alert").inner_text()  # the API's 422, as a message

    page.fill("#start-form textarea[name=overrides]", json.dumps(SMALL))
    page.click("#start-form button[type=submit]")
    page.click("a.started-run")
    page.wait_for_selector("#curve canvas")
    first = int(page.get_attribute("#curve", "data-points"))
    shot(page, screenshots, "run-starting")
    # The curve grows while the page stays as it is: htmx polls the run, uPlot redraws.
    # (Locator assertions, not wait_for_function: the pages' CSP forbids the eval it uses.)
    expect(page.locator("#curve")).to_have_attribute("data-points", "4", timeout=240_000)
    expect(page.locator("#status")).to_have_text("SUCCEEDED", timeout=60_000)
    assert first < 4
    assert page.locator("#stop").count() == 0  # a finished run has nothing to stop
    shot(page, screenshots, "run", docs_screenshots)

    page.reload()  # the watch link shows once the run has a checkpoint
    page.click("text=watch the policy")
    page.select_option("select[name=instruction]", "Push the red ball behind the blue ball")
    page.click("#watch-form button[type=submit]")
    page.wait_for_selector("img.episode", timeout=120_000)
    assert page.evaluate("document.querySelector('img.episode').naturalWidth") == 320
    assert page.inner_text("#verdict") in ("success", "no success")
    assert page.locator("table.steps tr").count() > 1
    shot(page, screenshots, "watch", docs_screenshots, "main")

    page.fill("input[name=custom]", "Shove the red ball so that it ends up behind the blue one")
    page.select_option("select[name=task]", "red_behind_blue")
    page.click("#watch-form button[type=submit]")
    expect(page.locator("#played")).to_contain_text("(a new instruction)", timeout=120_000)
    assert page.inner_text("#played h2") == "Shove the red ball so that it ends up behind the blue one"
    assert page.console.errors == []


def test_experiment_folder_shows_its_table_and_figure(page, screenshots: Path) -> None:
    log_in(page)
    page.goto("/ui/runs")
    page.click("text=clevr_grid_100k")
    assert page.locator("table.results tr").count() == 1 + 5
    expect(page.locator("img.figure")).to_have_js_property("complete", True)
    assert page.locator("img.figure").evaluate("img => img.naturalWidth") > 0
    shot(page, screenshots, "experiment")
    assert page.console.errors == []


def test_pages_fetch_nothing_from_elsewhere(page, trainer_url: str) -> None:
    log_in(page)
    requested: list[str] = []
    page.on("request", lambda r: requested.append(r.url))
    page.goto("/ui/runs")
    page.wait_for_load_state("networkidle")
    time.sleep(0.1)
    assert requested and all(url.startswith(trainer_url) or url.startswith("data:") for url in requested), requested
