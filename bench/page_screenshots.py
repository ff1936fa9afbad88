"""The README's screenshots of the three views, against running services (SmolLM2 encoder, a trained run).

    .venv/bin/inclet-encoder serve &                                    # port 8000, SmolLM2
    INCLET_TRAINER_RUNS_DIR=RUNS .venv/bin/inclet-trainer serve &       # port 8100; RUNS holds a finished run
    .venv/bin/python bench/page_screenshots.py --run RUN_ID            # writes docs/screenshots/*.png

Drives Debian's chromium (`apt-get install chromium`) through Playwright. Prints what each view took.
"""

import argparse
import io
import time
from pathlib import Path

from PIL import Image
from playwright.sync_api import Page, sync_playwright

ROOT = Path(__file__).resolve().parents[1]


def save(page: Page, part: str, path: Path) -> None:
    """The view's `part`, in 128 colours: small files for the README."""
    png = page.locator(part).screenshot()
    Image.open(io.BytesIO(png)).convert("RGB").quantize(colors=128).save(path, optimize=True)
    print(f"{path.relative_to(ROOT)}: {path.stat().st_size / 1024:.0f} KB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trainer-url", default="http://127.0.0.1:8100")
    parser.add_argument("--run", required=True, help="a finished run of the trainer, for its page and watch view")
    parser.add_argument("--instruction", default="Shove the red ball so that it ends up behind the blue one")
    parser.add_argument("--watch", default="Can you move the red ball behind the blue ball")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "screenshots")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=["--no-sandbox"])
        page = browser.new_page(base_url=args.trainer_url, viewport={"width": 1000, "height": 900})

        started = time.monotonic()
        page.goto("/ui/")
        page.fill("textarea[name=instruction]", args.instruction)
        page.select_option("select[name=env]", "clevr_robot")
        page.click("#encode-form button[type=submit]")
        page.wait_for_selector("#neighbours", timeout=900_000)
        print(f"encode view: {time.monotonic() - started:.1f} s")
        save(page, "#result", args.out / "encode.png")

        page.goto(f"/ui/runs/{args.run}")
        page.wait_for_selector("#curve canvas")
        save(page, "main", args.out / "run.png")

        started = time.monotonic()
        page.goto(f"/ui/runs/{args.run}/watch")
        page.select_option("select[name=instruction]", args.watch)
        page.click("#watch-form button[type=submit]")
        page.wait_for_selector("img.episode", timeout=300_000)
        print(f"watch view: {time.monotonic() - started:.1f} s")
        save(page, "main", args.out / "watch.png")
        browser.close()


if __name__ == "__main__":
    main()
