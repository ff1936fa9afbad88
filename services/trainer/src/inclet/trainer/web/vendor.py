"""Fetch the pages' JavaScript and CSS (htmx, uPlot) from the npm registry into `static/vendor/`.

Run at install and image build time (`make install`, the trainer's Dockerfile), never by the service: the pages
must work offline. Standard library and `npm pack` only, so it runs before (or without) the venv, through npm's
own registry configuration. Each tarball is pinned by version and checked against its sha512 integrity; files
already there at the pinned versions are kept, so a build context that holds them fetches nothing (and needs no
npm).
"""

import base64
import hashlib
import io
import json
import shutil
import subprocess
import sys
import tarfile
import tempfile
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
    spec = f"{name}@{version}"
    npm = shutil.which("npm")
    if npm is None:
        raise SystemExit(f"{spec}: npm is not installed (apt-get install npm), and static/vendor/ lacks the file")
    with tempfile.TemporaryDirectory() as folder:
        packed = subprocess.run(
            [npm, "pack", spec, "--pack-destination", folder, "--json", "--silent"],
            capture_output=True,
            text=True,
            timeout=300,
        )
        if packed.returncode != 0:
            raise SystemExit(f"npm pack {spec} failed: {packed.stderr.strip()[-2000:]}")
        data = (Path(folder) / json.loads(packed.stdout)[0]["filename"]).read_bytes()
    algorithm, _, expected = integrity.partition("-")
    if base64.b64encode(hashlib.new(algorithm, data).digest()).decode() != expected:
        raise SystemExit(f"{spec}: the tarball does not match its pinned {algorithm} integrity")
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
