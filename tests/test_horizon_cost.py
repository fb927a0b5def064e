"""benchmarks/horizon_cost.py: the cost of a growing history, at tiny sizes (the table's shape, not its numbers)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / "benchmarks" / "horizon_cost.py"
sys.path.insert(0, str(REPO / "benchmarks"))

from horizon_cost import COLUMNS_STEP, COLUMNS_TRAIN  # noqa: E402


def test_quick_run_prints_every_column_for_every_backbone_and_writes_its_plot(tmp_path):
    done = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--json", str(tmp_path / "h.json"),
                           "--plot", str(tmp_path / "h.png")], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert "| " + " | ".join(COLUMNS_TRAIN) + " |" in lines and "| " + " | ".join(COLUMNS_STEP) + " |" in lines
    rows = json.loads((tmp_path / "h.json").read_text())
    kinds = {"mamba2", "transformer", "lstm"}
    assert {(r["backbone"], r["L"]) for r in rows["train"]} == {(k, n) for k in kinds for n in (16, 64)}
    assert {(r["backbone"], r["t"]) for r in rows["step"]} == {(k, t) for k in kinds for t in (2, 8)}
    assert all(r["seconds"] > 0 and r["peak_mb"] >= 0 for r in rows["train"])
    assert all(r["ms"] > 0 and r["state_mb"] > 0 for r in rows["step"])
    kv = {r["t"]: r["state_mb"] for r in rows["step"] if r["backbone"] == "transformer"}
    ssm = {r["t"]: r["state_mb"] for r in rows["step"] if r["backbone"] == "mamba2"}
    assert kv[8] == 4 * kv[2] and ssm[8] == ssm[2]  # the KV cache grows with t, the recurrent state does not
    table_rows = [line for line in lines if line.startswith("| ") and not line.startswith("| backbone")]
    assert len(table_rows) == len(rows["train"]) + len(rows["step"])
    assert all(len(line.split("|")) == len(COLUMNS_TRAIN) + 2 for line in table_rows)
    assert (tmp_path / "h.png").stat().st_size > 10_000


def test_running_out_of_memory_is_a_cell_not_a_crash():
    """Under the address-space limit the allocator's failure is reported as OOM by the measuring process."""
    done = subprocess.run([sys.executable, str(SCRIPT), "--child", "mamba2", "4096", "--mem-limit-gb", "0.1",
                           "--repeats", "1", "--threads", "1"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    row = json.loads(done.stdout.splitlines()[-1])
    assert row["oom"] is True and (row["backbone"], row["L"]) == ("mamba2", 4096) and "seconds" not in row
