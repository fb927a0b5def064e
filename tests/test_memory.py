"""``PeakMemory`` measures what the process tree holds: a child's allocation counts, shared pages are not doubled."""

from __future__ import annotations

import subprocess
import sys
import time

import psutil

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
    assert "this process and 1 child process, proportional set size" in meter.summary()


def test_the_main_peak_is_the_kernels_and_never_below_what_is_resident_now():
    assert main_peak_rss() >= psutil.Process().memory_info().rss * 0.99
    assert PeakMemory().summary() is None  # nothing sampled, nothing said
