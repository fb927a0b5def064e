"""A measuring instrument for ``kill_resume.py``, not part of the product: a callback that SIGKILLs its own
process at a chosen moment of a fit, given as JSON in ``$MTIL_KILL_AT``:

- ``{"phase": "train", "epoch": e, "index": k}``: after training batch k of epoch e;
- ``{"phase": "validation", "epoch": e, "index": k}``: after validation batch k of epoch e;
- ``{"phase": "rollout", "epoch": e, "delay_ms": d}``: d ms into the rollouts at the end of epoch e's
  validation (list this callback before the rollout callback);
- ``{"phase": "checkpoint", "epoch": e, "delay_us": d}``: d µs after the temporary file of epoch e's last.ckpt
  appears, i.e. while it is being written, fsynced or renamed (at the latest just before the rename);
- ``{"phase": "train_end"}``: when training ends, before the fit's closing rollouts and uploads.

``"signal": "SIGTERM"`` (or any signal's name) in the plan sends that signal instead of SIGKILL: a scheduler's
preemption, which the fit handles, where SIGKILL leaves it no say.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import lightning as L


PLAN: dict[str, Any] = {}


def die() -> None:
    os.kill(os.getpid(), getattr(signal, PLAN.get("signal", "SIGKILL")))


class KillAt(L.Callback):
    def __init__(self) -> None:
        self.plan: dict[str, Any] = json.loads(os.environ.get("MTIL_KILL_AT", "{}") or "{}")
        PLAN.update(self.plan)

    def _at(self, trainer: L.Trainer, phase: str) -> bool:
        return self.plan.get("phase") == phase and trainer.current_epoch == self.plan.get("epoch") and not trainer.sanity_checking

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: Any, outputs: Any, batch: Any, batch_idx: int) -> None:
        if self._at(trainer, "train") and batch_idx == self.plan.get("index", 0):
            die()

    def on_validation_batch_end(self, trainer: L.Trainer, pl_module: Any, outputs: Any, batch: Any, batch_idx: int,
                                dataloader_idx: int = 0) -> None:
        if self._at(trainer, "validation") and batch_idx == self.plan.get("index", 0):
            die()

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        if self._at(trainer, "rollout"):
            threading.Timer(self.plan.get("delay_ms", 0) / 1000, die).start()

    def on_train_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        if self.plan.get("phase") == "train_end":
            die()

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: Any) -> None:
        if not self._at(trainer, "checkpoint"):
            return
        run_dir = Path(trainer.checkpoint_callback.dirpath)
        delay = self.plan.get("delay_us", 0) / 1e6

        def watch() -> None:
            while True:
                if any(run_dir.glob(".last.ckpt.tmp-*")):
                    if delay:
                        time.sleep(delay)
                    die()
                    return  # a signal the fit handles (SIGTERM) returns here: once is enough
                time.sleep(20e-6)

        threading.Thread(target=watch, daemon=True).start()
        # if the watcher has not fired by the time the temporary is renamed (a write faster than its polling),
        # the kill lands just before the rename: written and fsynced, not yet in place
        real_replace = os.replace

        def replace(src: Any, dst: Any, *args: Any, **kwargs: Any) -> None:
            if ".last.ckpt.tmp-" in str(src):
                die()
            real_replace(src, dst, *args, **kwargs)

        os.replace = replace
