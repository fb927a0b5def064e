"""``PeakMemory``: the most memory a fit held, this process and its data-loader workers together; and, before
the first batch of a fit with cameras, what its batches' frames will take.

    memory     a batch of 8 trajectories x 400 steps holds 2.95 GB of frames; with 2 workers (1 batch ahead each)
               up to 3 batches, 8.85 GB, at once (available now: 21.3 GB)
    ...
    memory     peak 6.12 GB (this process and 2 child processes, anonymous + shared memory; sampled every 0.5 s);
               this process alone: 4.80 GB resident at most

Image fits are bounded by memory before they are bounded by time (a 24 GB machine, 8 trajectories of 400 frames
at 480x640 are 2.9 GB per batch and camera, and every worker prepares batches ahead), so every fit measures it:
a sampling thread adds up the anonymous memory of the process tree and the shared memory created since the fit
started (where the batches travel from the workers; ``tree_memory``); the main process's own peak is the
kernel's exact ``ru_maxrss``. Children are data-loader workers and simulator subprocesses. Both go to the run as the tags ``peak_memory_gb`` and ``peak_rss_main_gb``
and into the lines a fit ends with. ``python -m mtil fit`` adds it to every fit.
"""

from __future__ import annotations

import math
import resource
import sys
import threading
from typing import Any

import lightning as L
import psutil
from lightning.pytorch.callbacks import Callback

from mtil.tracking import mlflow_logger

GB = 1e9


def _pss_anon_kb(pid: int) -> int | None:
    """Linux ``Pss_Anon`` of a process (its anonymous pages, those shared copy-on-write with a forked parent
    split between them), None where the kernel does not give it."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss_Anon:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def shmem_bytes() -> int | None:
    """The system's shared memory in use (Linux ``Shmem`` of /proc/meminfo), None elsewhere."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("Shmem:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def tree_memory(proc: psutil.Process, shmem_base: int | None = None) -> tuple[int, int]:
    """(bytes, processes) that ``proc`` and its live descendants hold.

    On Linux: their anonymous memory (``Pss_Anon``: a page a forked worker still shares with the main process
    counts once, split between them) plus the shared memory created since ``shmem_base`` (the system's
    ``Shmem``) — data-loader batches live in shared memory, and a batch a worker has queued but the main process
    has not yet received is mapped by no process, so no per-process figure sees it; another program's shared
    memory created meanwhile would count too. Elsewhere: the processes' PSS or RSS."""
    total, n = 0, 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            if p.status() == psutil.STATUS_ZOMBIE:
                continue  # ended, not yet reaped: it holds no memory, and is not a process that runs
            anon = _pss_anon_kb(p.pid)
            if anon is None:
                info = p.memory_full_info()
                anon = getattr(info, "pss", info.rss) // 1024
            total += anon * 1024
            n += 1
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue  # a worker that ended between listing and reading
    shm = shmem_bytes()
    if shm is not None and shmem_base is not None:
        total += max(shm - shmem_base, 0)
    return total, n


def main_peak_rss() -> int:
    """This process's peak resident set, in bytes (the kernel's ru_maxrss: KiB on Linux, bytes on macOS)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak if sys.platform == "darwin" else peak * 1024


def frames_in_flight_note(datamodule: Any) -> str | None:
    """Before the first batch: what the frames of whole-trajectory batches will take, with the loader's workers
    and the batches they prepare ahead, against the memory available now (None without cameras, for window
    batches, or for a data module that cannot tell its trajectories' lengths)."""
    spec = getattr(datamodule, "obs_spec", None)
    train = getattr(datamodule, "train_set", None)
    if not spec or getattr(datamodule, "window_spec", None) is not None or not callable(getattr(train, "lengths", None)):
        return None
    cached = getattr(train, "feature_dirs", None) or {}
    cams = {k: s for k, s in spec.items() if len(s) == 3 and k not in cached}
    lengths = train.lengths()
    if not cams or not lengths:
        return None
    b, t = min(int(datamodule.batch_size), len(lengths)), max(lengths)
    per_batch = b * t * sum(math.prod(s) for s in cams.values())  # uint8 frames
    workers = int(getattr(datamodule, "num_workers", 0))
    ahead = (datamodule.batches_ahead(train) or 2) if workers and hasattr(datamodule, "batches_ahead") else 0
    batches = 1 + workers * ahead
    available = psutil.virtual_memory().available
    loaders = (f"with {workers} worker{'s' if workers != 1 else ''} ({ahead} batch{'es' if ahead != 1 else ''} ahead "
               f"each) up to {batches} batches, {batches * per_batch / GB:.2f} GB, at once" if workers
               else "read in this process (no workers), one at a time")
    text = (f"memory     a batch of {b} trajectories x {t} steps holds {per_batch / GB:.2f} GB of frames; {loaders} "
            f"(available now: {available / GB:.1f} GB)")
    if batches * per_batch > 0.6 * available:
        text += ("\n           that is most of what is available, before the encoder's activations: lower "
                 "data.init_args.batch_size or num_workers, or resize (image_size)")
    return text


class PeakMemory(Callback):
    """Samples the process tree's memory every ``interval_s`` from fit start to fit end (rank zero only)."""

    def __init__(self, interval_s: float = 0.5) -> None:
        self.interval_s = interval_s
        self.peak_bytes, self.peak_processes = 0, 0
        self.peak_rss_main: int | None = None  # ru_maxrss at fit end: the tag and the summary line give this one
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._stop.clear()
        proc = psutil.Process()
        base = shmem_bytes()

        def sample() -> None:
            while True:
                used, n = tree_memory(proc, base)
                if used > self.peak_bytes:
                    self.peak_bytes, self.peak_processes = used, n
                if self._stop.wait(self.interval_s):
                    return

        self._thread = threading.Thread(target=sample, name="mtil-peak-memory", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.is_global_zero:
            try:
                note = frames_in_flight_note(getattr(trainer, "datamodule", None))
            except Exception:  # noqa: BLE001 - an estimate must never stop a fit
                note = None
            if note:
                print(note, flush=True)
            self.start()

    def on_fit_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.finish(trainer)

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self.finish(trainer)

    def finish(self, trainer: L.Trainer) -> None:
        if self._thread is None:
            return
        self.stop()
        self.peak_rss_main = main_peak_rss()
        logger = mlflow_logger(trainer)
        if logger is not None:
            logger.experiment.set_tag(logger.run_id, "peak_memory_gb", f"{self.peak_bytes / GB:.2f}")
            logger.experiment.set_tag(logger.run_id, "peak_rss_main_gb", f"{self.peak_rss_main / GB:.2f}")

    def summary(self) -> str | None:
        """The fit-end line (None when nothing was sampled)."""
        if not self.peak_bytes:
            return None
        children = self.peak_processes - 1
        rss = self.peak_rss_main if self.peak_rss_main is not None else main_peak_rss()  # the fit's, as its tag
        who = f"this process and {children} child process{'es' if children != 1 else ''}" if children else "this process"
        return (f"memory     peak {self.peak_bytes / GB:.2f} GB ({who}, anonymous + shared memory; sampled every "
                f"{self.interval_s:g} s); this process alone: {rss / GB:.2f} GB resident at most")
