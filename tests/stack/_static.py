"""Readers for the files no engine runs here: Dockerfiles, the Makefile's install lines, pyprojects."""

import json
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Dockerfile:
    """A Dockerfile as (INSTRUCTION, arguments) pairs, continuation lines joined, comments dropped."""

    path: Path
    instructions: list[tuple[str, str]] = field(default_factory=list)

    @classmethod
    def parse(cls, path: Path) -> "Dockerfile":
        out = cls(path)
        logical = ""
        for raw in path.read_text().splitlines():
            line = raw.strip()
            if not logical and (not line or line.startswith("#")):
                continue
            if logical and line.startswith("#"):
                continue  # a comment inside a continued instruction
            if line.endswith("\\"):
                logical += line[:-1] + " "
                continue
            logical += line
            keyword, _, args = logical.partition(" ")
            out.instructions.append((keyword.upper(), args.strip()))
            logical = ""
        assert not logical, f"{path}: dangling line continuation"
        return out

    def all(self, keyword: str) -> list[str]:
        return [args for kw, args in self.instructions if kw == keyword]

    def one(self, keyword: str) -> str:
        found = self.all(keyword)
        assert len(found) == 1, f"{self.path.name}: expected one {keyword}, found {found}"
        return found[0]

    def env(self) -> dict[str, str]:
        values: dict[str, str] = {}
        for args in self.all("ENV"):
            for token in shlex.split(args):
                key, sep, value = token.partition("=")
                assert sep, f"{self.path.name}: use ENV KEY=VALUE, got {args!r}"
                values[key] = value
        return values

    def pip_installs(self) -> list[list[str]]:
        """The arguments of every `pip install` in RUN steps (one list per command)."""
        commands: list[list[str]] = []
        for args in self.all("RUN"):
            for command in re.split(r"&&|;", args):
                words = shlex.split(command)
                if words[:1] in (["pip"], ["pip3"]) and words[1:2] == ["install"]:
                    commands.append(words[2:])
                elif words[:4] == ["python", "-m", "pip", "install"]:
                    commands.append(words[4:])
        return commands

    def exec_form(self, keyword: str) -> list[str]:
        value = json.loads(self.one(keyword))
        assert isinstance(value, list), f"{self.path.name}: {keyword} must use the JSON (exec) form"
        return value


@dataclass(frozen=True)
class Project:
    name: str
    path: str  # relative to the repository root
    dependencies: tuple[str, ...]
    scripts: dict[str, str]


def requirement_name(requirement: str) -> str:
    return re.split(r"[\s\[<>=!~;@(]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def local_projects() -> dict[str, Project]:
    """Every distribution in the repository, by name."""
    projects = {}
    folders = [ROOT / "shared", *sorted((ROOT / "clients").glob("*")), *sorted((ROOT / "services").glob("*"))]
    for pyproject in [folder / "pyproject.toml" for folder in folders if (folder / "pyproject.toml").exists()]:
        data = tomllib.loads(pyproject.read_text())["project"]
        path = str(pyproject.parent.relative_to(ROOT))
        projects[data["name"]] = Project(
            data["name"], path, tuple(data.get("dependencies", [])), dict(data.get("scripts", {}))
        )
    return projects


def local_closure(name: str) -> set[str]:
    """`name` and the repository distributions it depends on, recursively."""
    projects = local_projects()
    seen: set[str] = set()
    todo = [name]
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        seen.add(current)
        todo.extend(d for d in map(requirement_name, projects[current].dependencies) if d in projects)
    return seen


def makefile_installs() -> list[list[str]]:
    """The arguments of each `$(PIP) install` line of the Makefile."""
    commands = []
    for line in (ROOT / "Makefile").read_text().splitlines():
        line = line.strip()
        if line.startswith("$(PIP) install"):
            commands.append(shlex.split(line.removeprefix("$(PIP) install")))
    return commands


def makefile_local_targets() -> dict[str, str]:
    """Local paths the Makefile installs (`-e PATH[extras]`), by path without extras -> the full target."""
    targets = {}
    for words in makefile_installs():
        for i, word in enumerate(words):
            if word == "-e":
                target = words[i + 1]
                targets[target.split("[")[0]] = target
    return targets
