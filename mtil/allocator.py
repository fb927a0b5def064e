"""glibc's allocator for training: freed memory kept in the process (``MTIL_MALLOC=keep``) or handed back.

glibc serves every allocation over its mmap threshold (128 kB, rising to at most 32 MB) with a fresh ``mmap`` and
unmaps it when it is freed. A training step's activations are such allocations, so every step faults them in again
page by page, the kernel zeroing each page: the CPU image fit of ``conf/act_cpu.yaml`` spent a third of its CPU
time in the kernel on a 2-core VM, and its steps took 8.2 s kept against 11-18 s (RESULTS.md §9, session 47).
``MTIL_MALLOC=keep`` turns glibc's mmap and trimming off in the process (``mallopt``: ``M_MMAP_MAX`` 0,
``M_TRIM_THRESHOLD`` -1), so what a step frees the next one reuses; the process then holds its peak until it
exits, as PyTorch's CUDA caching allocator holds GPU memory. Unset or ``system``: glibc's defaults.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys
from collections.abc import Mapping

ENV = "MTIL_MALLOC"
CHOICES = ("system", "keep")
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # mallopt's parameters, from <malloc.h>


def setting(environ: Mapping[str, str] = os.environ) -> str:
    """``MTIL_MALLOC`` as given, normalised (unset or empty: ``system``); not checked against ``CHOICES``."""
    return environ.get(ENV, "").strip().lower() or "system"


def configure_allocator(environ: Mapping[str, str] = os.environ) -> str | None:
    """Applies ``MTIL_MALLOC`` to this process (and the processes it forks); the line to print, or None."""
    value = setting(environ)
    if value not in CHOICES:
        raise SystemExit(f"error: {ENV}={environ[ENV]!r}: expected one of {', '.join(CHOICES)}")
    if value == "system":
        return None
    libc = platform.libc_ver()[0]
    if not sys.platform.startswith("linux") or libc != "glibc":
        return f"allocator  {ENV}=keep left out: the C library here is {libc or sys.platform}, not glibc"
    mallopt = ctypes.CDLL(None).mallopt
    if mallopt(M_MMAP_MAX, 0) != 1 or mallopt(M_TRIM_THRESHOLD, -1) != 1:
        return f"allocator  {ENV}=keep left out: glibc's mallopt refused it"
    return f"allocator  freed memory stays in the process ({ENV}=keep: glibc's mmap and trimming off)"


def kernel_share_note(user_s: float, system_s: float, environ: Mapping[str, str] = os.environ) -> str | None:
    """A hint when a CPU fit's training steps spent over a fifth of their CPU time in the kernel (page faults of
    memory freed and allocated again, most often) and ``MTIL_MALLOC=keep`` is not set; None otherwise."""
    total = user_s + system_s
    if total <= 0 or system_s / total <= 0.2 or setting(environ) == "keep":
        return None
    return (f"           {system_s / total:.0%} of these steps' CPU time was in the kernel: {ENV}=keep in the "
            "environment may make them faster (README: Freed memory on a CPU)")
