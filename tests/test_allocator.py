"""MTIL_MALLOC: glibc keeps what a step frees (keep) or hands it back to the kernel (system, the default)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import REPO
from mtil.allocator import configure_allocator, kernel_share_note

GLIBC = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="mallopt and /proc/self/statm are glibc/Linux's")

# 256 MB of touched tensor, then freed: how much of it leaves the resident set
FREED = """
import os, torch
from mtil.allocator import configure_allocator
print(configure_allocator())
rss = lambda: int(open("/proc/self/statm").read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
x = torch.ones(64 * 2**20)
before = rss()
del x
print(before - rss())
"""


def run(code: str, malloc: str | None) -> list[str]:
    env = {k: v for k, v in os.environ.items() if k != "MTIL_MALLOC"}
    if malloc is not None:
        env["MTIL_MALLOC"] = malloc
    proc = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.splitlines()


@GLIBC
def test_keep_holds_freed_memory_where_glibc_hands_it_back():
    note, released = run(FREED, None)
    assert note == "None" and int(released) > 200 * 2**20  # glibc's default: the tensor's mmap is unmapped
    note, released = run(FREED, "keep")
    assert note.startswith("allocator  freed memory stays in the process (MTIL_MALLOC=keep")
    assert abs(int(released)) < 20 * 2**20  # kept for the next allocation


@GLIBC
def test_the_cli_says_when_it_keeps_freed_memory():
    code = "import sys; from mtil.cli import main; main(['runs', '--help'])"
    assert not any(line.startswith("allocator") for line in run(code, None))
    assert run(code, "keep")[0].startswith("allocator  freed memory stays in the process")


def test_an_unknown_value_stops_naming_the_variable_and_the_choices():
    with pytest.raises(SystemExit, match=r"MTIL_MALLOC='kep': expected one of system, keep"):
        configure_allocator({"MTIL_MALLOC": "kep"})
    assert configure_allocator({"MTIL_MALLOC": "system"}) is None and configure_allocator({}) is None


def test_the_pace_hint_comes_when_the_kernel_takes_over_a_fifth():
    note = kernel_share_note(10.0, 5.0, {})
    assert note is not None and "33% of these steps' CPU time was in the kernel: MTIL_MALLOC=keep" in note
    assert kernel_share_note(10.0, 2.0, {}) is None  # 17%
    assert kernel_share_note(10.0, 5.0, {"MTIL_MALLOC": "keep"}) is None  # already kept
    assert kernel_share_note(0.0, 0.0, {}) is None
