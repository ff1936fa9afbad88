"""Print the third-party requirements of repository projects, one per line, for a cached `pip install -r`.

    python requirements.py PROJECT_DIR[extra,...] ...

Image builds install these from the pyproject files alone, before the source is copied, so that a change to the
code reuses the layer of dependencies. The repository's own projects (inclet-*) are left out: they are installed
afterwards from their source with --no-deps.
"""

import re
import sys
import tomllib
from pathlib import Path

LOCAL = re.compile(r"^inclet-[a-z]+\s*(;|$)")


def requirements(target: str) -> list[str]:
    folder, _, extras = target.partition("[")
    project = tomllib.loads((Path(folder) / "pyproject.toml").read_text())["project"]
    wanted = list(project.get("dependencies", []))
    for extra in filter(None, extras.rstrip("]").split(",")):
        wanted += project["optional-dependencies"][extra.strip()]
    return [r for r in wanted if not LOCAL.match(r)]


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print("\n".join(dict.fromkeys(r for target in sys.argv[1:] for r in requirements(target))))
