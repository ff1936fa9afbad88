"""The README's configuration table lists every setting of both services, with its real default."""

import re

import pytest
from pydantic.fields import FieldInfo

from inclet.encoder.settings import EncoderSettings
from inclet.trainer.settings import TrainerSettings
from tests.stack._static import ROOT

SETTINGS = [(EncoderSettings, "INCLET_ENCODER_"), (TrainerSettings, "INCLET_TRAINER_")]
README = (ROOT / "README.md").read_text()


def table_rows() -> dict[str, tuple[str, str]]:
    """variable -> (default, meaning) for every row of a table whose first cell is an `INCLET_*` variable."""
    rows = {}
    for line in README.splitlines():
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
def test_table_lists_every_setting(settings_cls: type, prefix: str) -> None:
    rows = table_rows()
    expected = {prefix + name.upper() for name in settings_cls.model_fields}
    documented = {name for name in rows if name.startswith(prefix)}
    assert documented == expected, f"missing: {expected - documented}, unknown: {documented - expected}"
    for name, field in settings_cls.model_fields.items():
        default, meaning = rows[prefix + name.upper()]
        assert default.startswith(documented_default(field)), (name, default, documented_default(field))
        assert meaning, name


def test_quick_start_commands() -> None:
    assert "make run" in README and "make test" in README
    assert "docker compose up" in README
    for route in ("/encode", "/healthz", "/readyz", "/info", "/metrics", "/runs", "/stop", "/logs"):
        assert route in README, route
