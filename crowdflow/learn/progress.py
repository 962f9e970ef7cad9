"""A rich progress bar for training: clips of the epoch, loss, stage, validation, ETA."""

from __future__ import annotations

import time

from crowdflow.ui import progress


class TrainProgress:
    """Context manager; `clip(done, total, stage, loss)`, `epoch(record)` and `work(what, done, total, unit)` are
    the train callbacks."""

    def __init__(self, epochs: int, *, variant_name: str, time_budget_s: float | None = None) -> None:
        self.epochs = epochs
        self.budget_s = time_budget_s  # the ETA is at most what is left of it
        self.deadline: float | None = None
        self.name = variant_name
        self.bar = progress("clips")
        self.task = None
        self.total_epochs_done = 0  # epochs finished (of this run, counted from 0 or the resumed epoch)
        self.work_task, self.work_unit = None, ""  # the output map's bar, once the epochs are done

    def __enter__(self) -> TrainProgress:
        self.bar.__enter__()
        self.deadline = None if self.budget_s is None else time.monotonic() + self.budget_s
        self.task = self.bar.add_task(f"train {self.name}", total=None, deadline=self.deadline)
        return self

    def __exit__(self, *exc) -> None:
        self.bar.__exit__(*exc)

    def clip(self, done: int, total: int, stage: str, loss: float) -> None:
        self.bar.update(self.task, total=total * self.epochs, completed=self.total_epochs_done * total + done,
                        description=f"train {self.name} [{stage}] epoch {self.total_epochs_done + 1}/{self.epochs} "
                                    f"loss {loss:.4f}")

    def work(self, what: str, done: int, total: int, unit: str) -> None:
        """The output map's fit after the epochs: `what` (rollouts, the closure's epochs) done of total, in units."""
        if self.work_task is None:
            self.bar.update(self.task, visible=False)
            self.work_task = self.bar.add_task(what, total=total, unit=unit, deadline=self.deadline)
        elif self.work_unit != unit or done == 0:
            self.bar.reset(self.work_task, total=total, description=what, unit=unit)
        self.work_unit = unit
        self.bar.update(self.work_task, completed=done, total=total, description=what)

    def note(self, line: str) -> None:
        self.bar.console.print(line)

    def epoch(self, r: dict) -> None:
        self.total_epochs_done = r["epoch"] + 1
        self.bar.console.print(f"epoch {r['epoch'] + 1:>3}  {r['stage']:<13} train {r['train_loss']:.4f}  "
                               f"val {r['val_loss']:.4f}  Errvel {r['val_errvel']:.4g}  {r['seconds']:.1f} s")
        if r.get("stopped"):
            self.bar.console.print(f"           {r['stopped']}")
