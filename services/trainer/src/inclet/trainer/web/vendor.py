"""Fetch the pages' JavaScript and CSS (htmx, uPlot) from the npm registry into `static/vendor/`.

Run at install and image build time (`make install`, the trainer's Dockerfile), never by the service: the pages
must work offline. Standard library only, so it runs before (or without) the venv. Each tarball is pinned by
version and checked against the registry's sha512 integrity; files already there at the pinned versions are kept,
so a build context that holds them fetches nothing. `INCLET_NPM_REGISTRY` names a mirror.
"""

import base64
import hashlib
import io
import json
import os
import sys
import tarfile
import urllib.request
from pathlib import Path

VENDOR_DIR = Path(__file__).parent / "static" / "vendor"
MANIFEST = VENDOR_DIR / "manifest.json"

# name: (version, the registry's dist.integrity, {file in the tarball: file in VENDOR_DIR})
PACKAGES: dict[str, tuple[str, str, dict[str, str]]] = {
    "htmx.org": (
        "2.0.11",
        "sha512-Thx/WtpeOQqSrqBCw/A1cwGJGg4UrVa3+sW0GmrM3p4gJgO89ecH4qtbnyzDDWFvBTqjnIMCgELTNt636dtamA==",
        {"package/dist/htmx.min.js": "htmx.min.js", "package/LICENSE": "htmx.LICENSE"},
    ),
    "uplot": (
        "1.6.32",
        "sha512-KIMVnG68zvu5XXUbC4LQEPnhwOxBuLyW1AHtpm6IKTXImkbLgkMy+jabjLgSLMasNuGGzQm/ep3tOkyTxpiQIw==",
        {
            "package/dist/uPlot.iife.min.js": "uPlot.iife.min.js",
            "package/dist/uPlot.min.css": "uPlot.min.css",
            "package/LICENSE": "uPlot.LICENSE",
        },
    ),
}


def pinned() -> dict[str, str]:
    return {name: version for name, (version, _, _) in PACKAGES.items()}


def missing(folder: Path = VENDOR_DIR) -> list[str]:
    """The vendored files absent from `folder` (all of them when its manifest names other versions)."""
    wanted = [target for _, _, files in PACKAGES.values() for target in files.values()]
    manifest = folder / MANIFEST.name
    if not manifest.exists() or json.loads(manifest.read_text()) != pinned():
        return wanted
    return [name for name in wanted if not (folder / name).exists()]


def _tarball(name: str, version: str, integrity: str) -> bytes:
    registry = os.environ.get("INCLET_NPM_REGISTRY") or "https://registry.npmjs.org"
    url = f"{registry.rstrip('/')}/{name}/-/{name.split('/')[-1]}-{version}.tgz"
    with urllib.request.urlopen(url, timeout=60) as response:
        data = response.read()
    algorithm, _, expected = integrity.partition("-")
    if base64.b64encode(hashlib.new(algorithm, data).digest()).decode() != expected:
        raise SystemExit(f"{url}: the download does not match its pinned {algorithm} integrity")
    return data


def fetch(folder: Path = VENDOR_DIR) -> list[str]:
    """Download and unpack what `missing` names; returns the files written."""
    if not missing(folder):
        return []
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (version, integrity, files) in PACKAGES.items():
        with tarfile.open(fileobj=io.BytesIO(_tarball(name, version, integrity))) as archive:
            for member, target in files.items():
                source = archive.extractfile(member)
                assert source is not None, f"{name}@{version} has no {member}"
                (folder / target).write_bytes(source.read())
                written.append(target)
    (folder / MANIFEST.name).write_text(json.dumps(pinned(), indent=2) + "\n")
    return written


if __name__ == "__main__":
    target = Path(sys.argv[1]) if len(sys.argv) > 1 else VENDOR_DIR
    done = fetch(target)
    print(f"vendor files in {target}: " + (f"fetched {', '.join(done)}" if done else "already there"))
