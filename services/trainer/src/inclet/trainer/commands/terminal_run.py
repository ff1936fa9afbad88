"""One stored run trained in this process for a command: its progress bar, Ctrl-C to checkpoint and stop."""

import signal
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from inclet.trainer.commands.progress_bar import ProgressBar
from inclet.trainer.runs.execute import execute_run
from inclet.trainer.runs.store import RunStore, Status, request_stop
from inclet.trainer.settings import TrainerSettings


def run_in_terminal(store: RunStore, run_id: str, settings: TrainerSettings) -> Status:
    """Train the stored run `run_id` here under a progress bar; prints and returns how it ended."""
    state = store.get(run_id)
    assert state is not None
    bar = ProgressBar(state.total_steps, initial=state.steps)
    try:
        with stop_on_interrupt(store, run_id):
            status = execute_run(store, run_id, settings.encoder(), listener=bar)
    finally:
        bar.close()
    state = store.get(run_id)
    assert state is not None
    print(f"run {run_id}: {status}" + (f" ({state.error})" if state.error else ""))
    print(f"run folder: {store.dir(run_id).resolve()}")
    return status


@contextmanager
def stop_on_interrupt(store: RunStore, run_id: str) -> Iterator[None]:
    """Ctrl-C asks the run to checkpoint and stop (resumable), rather than killing it mid-update."""

    def handler(signum: int, frame: object) -> None:
        print("\nstopping after a checkpoint (Ctrl-C again to abort)", file=sys.stderr)
        request_stop(store, run_id)
        signal.signal(signal.SIGINT, previous)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
