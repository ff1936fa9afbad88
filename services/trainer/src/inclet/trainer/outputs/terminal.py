"""Progress in a terminal or a log: tqdm bars that redraw in place on a TTY, and print a line every few seconds
when written to a file or a CI log (not one per tick or per change of description)."""

import sys
from typing import Any

from tqdm import tqdm

LOG_INTERVAL_S = 10.0  # seconds between a bar's lines when its output is not a terminal


class _LogBar(tqdm):
    """A bar for a log: a new description shows with the next timed line, not as a line of its own."""

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        super().set_description(desc, refresh=False)


def progress(**kwargs: Any) -> tqdm:
    """A tqdm bar (its usual arguments), paced for where it writes."""
    stream = kwargs.get("file") or sys.stderr
    if getattr(stream, "isatty", lambda: False)():
        return tqdm(**kwargs)
    return _LogBar(**{"mininterval": LOG_INTERVAL_S, "maxinterval": LOG_INTERVAL_S, **kwargs})
