"""Progress for the long stages: one-line printers, a stage timer, tqdm bars for the paper recipe's stack."""

from __future__ import annotations

import sys
import time


def printer(quiet: bool = False, prefix: str = "", stream=None):
    """A progress printer (stderr unless `stream`), or nothing when `quiet`."""
    if quiet:
        return lambda message: None
    return lambda message: print(f"{prefix}{message}", file=stream or sys.stderr, flush=True)


def stage_timer(quiet: bool, prefix: str = "verify: "):
    """(say, stages, start): `say(message)` prints it and charges the time since the previous
    message to that message's stage (its text before the first ':'), in `stages` (name → s)."""
    start = time.perf_counter()
    stages, last = {}, [start, None]
    note = printer(quiet, prefix)

    def say(message):
        now = time.perf_counter()
        if last[1] is not None:
            stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
        last[0], last[1] = now, message.split(":")[0]
        note(message)
    return say, stages, start


class Progress:
    """tqdm bars: stages (learners + meta), epochs of each network program, out-of-fold folds."""

    def __init__(self, quiet: bool, n_stages: int):
        self.quiet = quiet
        self.stages = self._bar(total=n_stages, desc="stack", unit="stage", position=0)
        self.inner = None
        self.started = False

    def _bar(self, **kw):
        from tqdm.auto import tqdm

        return tqdm(disable=self.quiet, file=sys.stderr, leave=False, dynamic_ncols=True, **kw)

    def open(self, desc, total, unit):
        self.close_inner()
        self.inner = self._bar(total=total, desc=desc, unit=unit, position=1)
        return self.inner

    def close_inner(self):
        if self.inner is not None:
            self.inner.close()
            self.inner = None

    def epoch_hook(self, desc, max_epochs, n_members):
        state = {"bar": None}

        def hook(epoch, active, value=None):
            if state["bar"] is None or state["bar"] is not self.inner:
                state["bar"] = self.open(f"{desc} epochs ({n_members} members)", max_epochs, "epoch")
            if active and epoch + 1 > state["bar"].n:
                state["bar"].update(epoch + 1 - state["bar"].n)
        return hook

    def close(self):
        self.close_inner()
        self.stages.close()

