"""``PeakMemory`` measures what the process tree holds: a child's allocation counts, and so does shared memory
(where data-loader batches travel), once."""

from __future__ import annotations

import subprocess
import sys
import time

import psutil
import pytest

from callbacks.memory import PeakMemory, main_peak_rss, tree_memory


def test_a_childs_allocation_is_in_the_peak_and_released_memory_is_not_current():
    meter = PeakMemory(interval_s=0.05)
    base, _ = tree_memory(psutil.Process())
    meter.start()
    # a child touching 400 MB of pages, as a data-loader worker holding prefetched batches would
    child = subprocess.Popen([sys.executable, "-c", "import numpy as np, time; a = np.ones(50_000_000); print(1, flush=True); time.sleep(1.5)"],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "1"
    time.sleep(0.5)
    child.wait()
    meter.stop()
    assert meter.peak_processes >= 2
    assert meter.peak_bytes - base > 0.35e9, (meter.peak_bytes, base)
    after, n = tree_memory(psutil.Process())
    assert n == 1 and after - base < 0.2e9  # the child is gone: the tree holds what it held before
    assert "this process and 1 child process, anonymous + shared memory" in meter.summary()


def test_a_child_that_ended_unreaped_is_not_counted():
    """A zombie (ended, not yet waited for) holds no memory and runs nothing: the tree is this process alone."""
    alone = tree_memory(psutil.Process())[1]
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 60
    while psutil.Process(child.pid).status() != psutil.STATUS_ZOMBIE and time.monotonic() < deadline:
        time.sleep(0.05)
    assert psutil.Process(child.pid).status() == psutil.STATUS_ZOMBIE
    assert tree_memory(psutil.Process())[1] == alone
    child.wait()


def test_the_main_peak_is_the_kernels_and_never_below_what_is_resident_now():
    assert main_peak_rss() >= psutil.Process().memory_info().rss * 0.99
    assert PeakMemory().summary() is None  # nothing sampled, nothing said


LINUX_ONLY = pytest.mark.skipif(sys.platform != "linux", reason="Pss_Anon and Shmem are Linux's /proc figures")


@LINUX_ONLY
def test_shared_memory_counts_once():
    """A batch in shared memory (as a worker hands it over) counts once, whether or not a process maps it."""
    import torch

    from callbacks.memory import shmem_bytes

    meter = PeakMemory(interval_s=0.05)
    base, _ = tree_memory(psutil.Process(), shmem_bytes())
    meter.start()
    storage = torch.UntypedStorage._new_shared(75_000_000)  # 75 MB, as a worker allocates a padded batch
    batch = torch.empty(0, dtype=torch.uint8).set_(storage).fill_(1)
    time.sleep(0.4)
    meter.stop()
    grown = meter.peak_bytes - base
    assert 0.06e9 < grown < 0.12e9, grown  # once: as shared memory, not again as the process's own
    del batch, storage


def _sleep(seconds: float) -> None:
    time.sleep(seconds)


@LINUX_ONLY
def test_pages_a_forked_worker_shares_with_its_parent_count_once():
    """A forked data-loader worker shares the parent's pages copy-on-write: they count once, not per process."""
    import multiprocessing as mp

    import numpy as np

    held = np.ones(25_000_000)  # 200 MB in this process before the fork
    alone, _ = tree_memory(psutil.Process())
    child = mp.get_context("fork").Process(target=_sleep, args=(1.5,))
    child.start()
    time.sleep(0.5)
    both, n = tree_memory(psutil.Process())
    child.join()
    assert n == 2 and both - alone < 0.1e9, (alone, both)
    del held


def test_the_frames_in_flight_are_said_before_the_first_batch_and_too_much_is_flagged():
    from callbacks.memory import frames_in_flight_note

    class Train:
        feature_dirs: dict = {}

        @staticmethod
        def lengths():
            return [400, 380, 400, 120]

    class Data:
        obs_spec = {"top": [3, 480, 640], "qpos": [14]}
        train_set, batch_size, num_workers, window_spec = Train(), 8, 2, None

        def batches_ahead(self, dataset):
            return 1

    note = frames_in_flight_note(Data())
    per_batch = 4 * 400 * 3 * 480 * 640  # 4 trajectories (all there are), padded to 400 steps
    assert f"a batch of 4 trajectories x 400 steps holds {per_batch / 1e9:.2f} GB of frames" in note
    assert f"with 2 workers (1 batch ahead each) up to 3 batches, {3 * per_batch / 1e9:.2f} GB, at once" in note
    Data.obs_spec = {"top": [3, 4800, 6400]}  # 100x the pixels: more than any machine here has
    assert "that is most of what is available" in frames_in_flight_note(Data())
    Data.window_spec = object()  # window batches (ACT, Diffusion Policy): a few frames per sample, nothing said
    assert frames_in_flight_note(Data()) is None
