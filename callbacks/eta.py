"""``FitETA``: after a fit's first training steps, one line with its pace and how long the whole fit will take.

    pace       4.20 s/step on cpu (2 threads) over 5 steps: an epoch (492 steps) ~ 34 min, 500 epochs ~ 11.9 days
               (training steps only; validation and rollouts come on top)

Lightning's progress bar shows the rate and the time left in the current epoch; this says what the whole run
costs before one waits for it, which on a CPU can be weeks. Where the progress bar is off (a fit logged to a file,
as ``benchmarks/compare.py`` runs them), it also prints, at the end of an epoch at most every ``every_s``:

    progress   27 of 100 epochs (step 324/1200), val/loss 0.1135 at epoch 19, 14 min so far, ~38 min left

the time left measured on this fit's own steps since it started (or resumed), validation included; epochs are
counted as the closing lines count them (``finished after 27 epochs``, ``at epoch 19`` naming ``epoch019``).
On a CPU a fit with cameras also starts with a line estimating the image encoders' share (``image_cost_note``),
before a first step that may itself take minutes. ``python -m mtil fit`` adds it to every fit; the estimate is
also the run's tag ``eta_at_start``.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from collections.abc import Callable
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Callback
from lightning.pytorch.plugins.precision import Precision
from lightning.pytorch.utilities import rank_zero_only

from mtil.allocator import kernel_share_note
from mtil.tracking import mlflow_logger

FRAMES = 8  # frames per timed pass of each camera's encoder
SLOWER = 2.0  # a mixed precision this many times slower than full precision is worth a hint (timings are noisy)


def cpu_times() -> tuple[float, float]:
    """This process's user and system CPU seconds so far, all its threads."""
    t = os.times()
    return t.user, t.system


def duration(seconds: float) -> str:
    """A human length of time: '42 s', '34 min', '5.2 h', '11.9 days'."""
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} min"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} h"
    return f"{seconds / 86400:.1f} days"


def image_cost_note(pl_module: L.LightningModule, datamodule: Any, precision: Precision | None = None) -> str | None:
    """On a CPU, before the first step: what the image encoders will cost per epoch, from the fastest of three timed
    forward passes of ``FRAMES`` blank frames per camera (eval mode, no gradient, no random numbers drawn: the
    model and the training stream stay as they are; forward + backward is taken as 3x the forward; two frames
    were too few: per-call overhead hid that bf16 autocast halves the encoders' time on a CPU with bf16
    instructions). Timed under the trainer's ``precision`` (its autocast); under a mixed precision also without
    the autocast, with a hint when the autocast is the slower (bf16 on a CPU without bf16 instructions). None
    without cameras."""
    policy = getattr(pl_module, "policy", None)
    images = getattr(getattr(policy, "encoder", None), "images", None)
    if not images:
        return None
    spec = policy.obs_spec

    def per_step(context: Callable[[], Any]) -> float:
        seconds = 0.0
        for key, enc in images.items():
            was = enc.training
            enc.eval()
            frames = torch.zeros(FRAMES, *spec[key], dtype=torch.uint8, device=pl_module.device)
            with torch.no_grad(), context():
                enc(frames)  # warm-up
                best, spent = math.inf, 0.0
                for _ in range(3):  # the fastest of three: a shared CPU makes single fast passes noisy
                    t0 = time.monotonic()
                    enc(frames)
                    took = time.monotonic() - t0
                    best, spent = min(best, took), spent + took
                    if spent > 1.0:  # slow passes (large frames, emulated bf16) are steady: start-up stays short
                        break
            seconds += 3 * best / FRAMES  # per step's frame of this camera, forward + backward
            enc.train(was)
        return seconds

    precision = precision or Precision()  # Lightning's full precision: 32-true, no autocast
    name = str(precision.precision)
    seconds = per_step(precision.forward_context)
    shape = "x".join(str(d) for d in spec[next(iter(images))][1:])
    n = len(images)
    how = f"forward + backward estimated{'' if name in ('32-true', '32') else ', ' + name}"
    text = f"images     ~{seconds:.3g} s of encoder time per time step ({n} camera{'s' if n != 1 else ''}, {shape}, {how})"
    lengths = getattr(getattr(datamodule, "train_set", None), "lengths", None)
    if callable(lengths):
        steps = sum(lengths())
        text += f": {steps} time steps per epoch ~ {duration(seconds * steps)} per epoch for the encoders alone"
    if name.endswith("-mixed"):  # autocast over full-precision weights: the same pass without it is the comparison
        full = per_step(contextlib.nullcontext)
        if seconds > SLOWER * full:
            text += (f"\n           {name} is {seconds / full:.0f}x slower than 32-true for these encoders on "
                     f"this {pl_module.device.type}: pass --trainer.precision 32-true")
    return text


class FitETA(Callback):
    """Times training steps after the first ``skip`` (which pay for warm-up): ``steps`` of them, or as many as
    ``max_wait_s`` allows (at least one), then prints the estimate. Validation, rollouts and checkpoints between
    two steps are left out of the timing (an epoch shorter than the timed steps would otherwise count them).
    ``every_s``: without a progress bar, a progress line after an epoch when this long has passed since the last
    (None: never); not after the last epoch, which the fit's closing lines report."""

    def __init__(self, steps: int = 5, skip: int = 1, max_wait_s: float = 60.0, every_s: float | None = 60.0) -> None:
        if skip < 1:
            raise ValueError(f"FitETA: skip={skip} must be >= 1 (a step is timed from the end of the one before)")
        self.steps, self.skip, self.max_wait_s, self.every_s = steps, skip, max_wait_s, every_s
        self._start: tuple[float, int] | None = None  # (time, global step) when this fit's training started
        self._said = 0.0  # when the last progress line was printed
        self._val: tuple[int, float] | None = None  # (epoch, val/loss) of the last validation
        self._seen = 0
        self._last: float | None = None  # the end of the last timed interval: a step, or a pause between steps
        self._spent = 0.0
        self._cpu: tuple[float, float] | None = None  # this process's (user, system) CPU seconds when timing began
        self.estimate: dict[str, Any] | None = None

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if pl_module.device.type != "cpu" or not trainer.is_global_zero:
            return
        try:
            note = image_cost_note(pl_module, getattr(trainer, "datamodule", None), trainer.precision_plugin)
        except Exception:  # noqa: BLE001 - an estimate must never stop a fit
            note = None
        if note:
            print(note, flush=True)

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        if self.estimate is not None:
            return
        self._seen += 1
        now = time.monotonic()
        if self._last is not None:
            self._spent += now - self._last
        if self._seen >= self.skip:
            if self._last is None:
                self._cpu = cpu_times()
            self._last = now
        timed = self._timed
        if timed > 0 and (timed >= self.steps or self._spent >= self.max_wait_s):  # slow steps: say it after a minute
            self._report(trainer, pl_module, self._spent / timed, timed)

    @property
    def _timed(self) -> int:
        """Steps timed so far (those after the ``skip`` warm-up steps)."""
        return self._seen - self.skip

    def _resume_timing(self) -> None:
        """What ran since the last step (validation, rollouts, checkpoints) is not a training step's time."""
        if self._last is not None and self.estimate is None:
            self._last = time.monotonic()

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._resume_timing()
        val = trainer.callback_metrics.get("val/loss")
        if val is not None and not trainer.sanity_checking:
            self._val = (trainer.current_epoch, float(val))

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._start = (time.monotonic(), trainer.global_step)  # a resumed fit counts from where it resumed
        self._said = self._start[0]

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.every_s is None or trainer.progress_bar_callback is not None or self._start is None:
            return
        now, done = time.monotonic(), trainer.global_step
        last_epoch = trainer.max_epochs is not None and 0 < trainer.max_epochs <= trainer.current_epoch + 1
        if now - self._said < self.every_s or last_epoch:
            return
        total = trainer.estimated_stepping_batches  # only when a line is due: Lightning recomputes it per call
        if done >= total:
            return
        self._said = now
        self._progress(trainer, now, done, total)

    @rank_zero_only
    def _progress(self, trainer: L.Trainer, now: float, done: int, total: float) -> None:
        epochs = f" of {trainer.max_epochs}" if trainer.max_epochs and trainer.max_epochs > 0 else ""
        steps = f"/{total:.0f}" if math.isfinite(total) else ""
        text = f"progress   {trainer.current_epoch + 1}{epochs} epochs (step {done}{steps})"
        if self._val is not None:
            text += f", val/loss {self._val[1]:.4g} at epoch {self._val[0]}"
        t0, step0 = self._start
        text += f", {duration(now - t0)} so far"
        if math.isfinite(total) and done > step0:
            text += f", ~{duration((now - t0) * (total - done) / (done - step0))} left"
        print(text, flush=True)

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self._resume_timing()

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """A fit that ended before the estimate was due (a few steps, as in ``--trainer.max_steps 3``, which is
        how one measures a config's cost) still says its pace, over the steps it timed."""
        if self.estimate is None and self._timed > 0:
            self._report(trainer, pl_module, self._spent / self._timed, self._timed, ended=True)

    @rank_zero_only
    def _report(self, trainer: L.Trainer, pl_module: L.LightningModule, per_step: float, timed: int,
                ended: bool = False) -> None:
        """``ended``: the fit is over (cut short by ``trainer.max_steps``): say what all of ``max_epochs`` costs."""
        per_epoch_steps = trainer.num_training_batches if isinstance(trainer.num_training_batches, int) else None
        device = pl_module.device.type
        threads = torch.get_num_threads()
        where = f"{device} ({threads} thread{'s' if threads != 1 else ''})" if device == "cpu" else device
        text = f"pace       {per_step:.3g} s/step on {where} over {timed} step{'s' if timed != 1 else ''}"
        self.estimate = {"seconds_per_step": per_step}
        if per_epoch_steps:
            epoch_s = per_step * per_epoch_steps
            text += f": an epoch ({per_epoch_steps} steps) ~ {duration(epoch_s)}"
            epochs = trainer.max_epochs if trainer.max_epochs and trainer.max_epochs > 0 else None
            if epochs and ended:
                text += f"; {epochs} epoch{'s' if epochs != 1 else ''} ~ {duration(epoch_s * epochs)}"
            elif epochs:
                left = epochs - trainer.current_epoch
                total, what = epoch_s * left, f"{left} epoch{'s' if left != 1 else ''}"
                steps_left = max(trainer.max_steps - trainer.global_step, 0)
                if trainer.max_steps > 0 and per_step * steps_left < total:  # trainer.max_steps ends the fit first
                    total, what = per_step * steps_left, f"{steps_left} step{'s' if steps_left != 1 else ''} to max_steps"
                text += f", {what} ~ {duration(total)}"
                self.estimate["seconds_to_finish"] = total
        text += "\n           (training steps only; validation and rollouts come on top)"
        if device == "cpu" and self._cpu is not None:
            user, system = (b - a for a, b in zip(self._cpu, cpu_times()))
            hint = kernel_share_note(user, system)
            if hint:
                text += "\n" + hint
        print(text, flush=True)
        logger = mlflow_logger(trainer)
        if logger is not None:
            try:
                logger.experiment.set_tag(logger.run_id, "eta_at_start", text.splitlines()[0][11:])
            except Exception:  # noqa: BLE001 - an estimate must never fail the run
                pass
