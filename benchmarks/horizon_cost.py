"""What the whole history costs as it grows: MTIL's Mamba-2 backbone against the causal Transformer and the LSTM
at equal width (the paper's cost argument against attention).

    python benchmarks/horizon_cost.py [--lengths 100 300 1000 3000 10000] [--steps-at 10 100 1000 10000]
        [--kinds mamba2 transformer lstm] [--d-model 256] [--n-layers 4] [--threads 2] [--mem-limit-gb 16]
        [--compile] [--plot benchmarks/results/horizon_cost.png] [--json FILE] [--quick]

Training, per backbone and trajectory length L: one trajectory (batch 1) of L random d_model-wide encodings
through ``forward`` and a backward pass; the median seconds of the ``--repeats`` passes after the first (with an
even count, the slower middle one), and the peak resident memory the first pass adds (the process's high-water
mark reset just before it, minus its resident size then; a 16-step pass before it keeps one-off set-up out).
Each (backbone, L) runs in its own process under an address-space limit of ``--mem-limit-gb``, so running out of
memory is an ``OOM`` cell, not a killed machine; a backbone that ran out is not tried at longer L.

Control, per backbone and time step t: the latency of one ``step`` at batch 1 (inference mode) from the state
after t steps of history (the Transformer's KV cache then holds t positions; the recurrent states have a fixed
size). The t values are timed interleaved, so a drifting machine moves them together. ``× t0`` is the latency
over the latency at the first t.

Prints Markdown tables; ``--plot`` draws both against L and t (log-log), ``--json`` keeps the rows.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from bench_scan import interleaved  # noqa: E402  (median seconds of functions called in turn)
from mtil.nn.backbone import BackboneConfig, build_backbone  # noqa: E402

COLUMNS_TRAIN = ["backbone", "L", "s / trajectory", "peak MB", "MB / 1k steps"]
COLUMNS_STEP = ["backbone", "t", "ms / step", "× t0", "state MB"]


def make(kind: str, d_model: int, n_layers: int, compile_step: bool = False) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_backbone(BackboneConfig(kind=kind, d_model=d_model, n_layers=n_layers, compile=compile_step))


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _reset_peak() -> bool:
    """Reset the kernel's resident high-water mark (Linux >= 4.0); False where that is not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def train_child(kind: str, length: int, d_model: int, n_layers: int, repeats: int, threads: int, mem_limit_gb: float) -> dict:
    """One (backbone, L) measurement; runs in its own process (``--child``)."""
    torch.set_num_threads(threads)
    model = make(kind, d_model, n_layers).train()
    x = torch.randn(1, length, d_model)
    limit = _status_kb("VmSize") * 1024 + int(mem_limit_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    row = {"backbone": kind, "L": length, "params": sum(p.numel() for p in model.parameters())}

    def once(inputs=x) -> None:
        y, _ = model(inputs)
        y.square().mean().backward()
        model.zero_grad(set_to_none=True)

    once(x[:, :16])  # the autograd engine's and the kernels' one-off set-up, kept out of the peak
    try:
        exact = _reset_peak()
        base = _status_kb("VmRSS")
        t0 = time.perf_counter()
        once()
        first = time.perf_counter() - t0
        row["peak_mb"] = ((_status_kb("VmHWM") if exact else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) - base) / 1024
        times = [first]
        for _ in range(repeats - 1):
            t0 = time.perf_counter()
            once()
            times.append(time.perf_counter() - t0)
        # the first pass includes one-off costs; with more than one pass it is left out of the median
        times = times[1:] if len(times) > 1 else times
        row["seconds"] = sorted(times)[len(times) // 2]
    except (RuntimeError, MemoryError) as e:  # the allocator under RLIMIT_AS: "can't allocate memory"
        if "alloc" not in str(e).lower() and not isinstance(e, MemoryError):
            raise
        row["oom"] = True
    return row


def train_rows(args) -> list[dict]:
    rows = []
    for kind in args.kinds:
        for length in args.lengths:
            cmd = [sys.executable, str(Path(__file__).resolve()), "--child", kind, str(length), "--d-model", str(args.d_model),
                   "--n-layers", str(args.n_layers), "--repeats", str(args.repeats), "--threads", str(args.threads),
                   "--mem-limit-gb", str(args.mem_limit_gb)]
            started = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True, cwd=str(REPO))
            if done.returncode == 0:
                row = json.loads(done.stdout.strip().splitlines()[-1])
            elif done.returncode in (-9, 137):  # killed by the kernel's OOM killer despite the limit
                row = {"backbone": kind, "L": length, "oom": True}
            else:
                sys.exit(f"horizon_cost: the {kind} run at L={length} failed:\n{done.stderr[-2000:]}")
            rows.append(row)
            cell = "OOM" if row.get("oom") else f"{row['seconds']:.3f} s, +{row['peak_mb']:.0f} MB"
            print(f"  train {kind} L={length}: {cell} ({time.perf_counter() - started:.0f} s wall)", file=sys.stderr, flush=True)
            if row.get("oom"):
                break  # longer trajectories need more
    return rows


def state_mb(state) -> float:
    """Bytes of every tensor in a (nested tuple) state, in MB."""
    if isinstance(state, torch.Tensor):
        return state.numel() * state.element_size() / 2**20
    return sum(state_mb(part) for part in state)


def step_rows(args) -> list[dict]:
    torch.set_num_threads(args.threads)
    variants = [(kind, False) for kind in args.kinds]
    if args.compile and "mamba2" in args.kinds:
        variants.insert(args.kinds.index("mamba2") + 1, ("mamba2", True))
    rows = []
    for kind, compiled in variants:
        model = make(kind, args.d_model, args.n_layers, compiled).eval()
        name = kind + (" (compiled step)" if compiled else "")
        with torch.inference_mode():
            states = {}
            for t in args.steps_at:  # the state after t steps of history
                _, states[t] = model(torch.randn(1, t, args.d_model))
            x = torch.randn(1, args.d_model)

            def stepper(state):
                def run() -> None:
                    for _ in range(args.step_calls):
                        model.step(x, state)
                return run

            seconds = interleaved([stepper(states[t]) for t in args.steps_at], args.step_repeats, "cpu")
        for t, s in zip(args.steps_at, seconds):
            rows.append({"backbone": name, "t": t, "ms": 1e3 * s / args.step_calls, "ratio": s / seconds[0],
                         "state_mb": state_mb(states[t])})
        print(f"  step {name}: " + ", ".join(f"t={r['t']} {r['ms']:.2f} ms" for r in rows[-len(args.steps_at):]),
              file=sys.stderr, flush=True)
    return rows


def tables(train: list[dict], steps: list[dict]) -> str:
    out = ["| " + " | ".join(COLUMNS_TRAIN) + " |", "|---|---:|---:|---:|---:|"]
    for r in train:
        if r.get("oom"):
            out.append(f"| {r['backbone']} | {r['L']} | OOM | OOM | - |")
        else:
            out.append(f"| {r['backbone']} | {r['L']} | {r['seconds']:.3f} | {r['peak_mb']:.0f} | {1000 * r['peak_mb'] / r['L']:.1f} |")
    out += ["", "| " + " | ".join(COLUMNS_STEP) + " |", "|---|---:|---:|---:|---:|"]
    for r in steps:
        out.append(f"| {r['backbone']} | {r['t']} | {r['ms']:.3f} | {r['ratio']:.2f} | {r['state_mb']:.2f} |")
    return "\n".join(out)


def plot(train: list[dict], steps: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    colour = {"mamba2": "C0", "transformer": "C1", "lstm": "C2"}  # the same backbone, the same colour
    for kind in dict.fromkeys(r["backbone"] for r in train):
        ok = [r for r in train if r["backbone"] == kind and not r.get("oom")]
        axes[0].plot([r["L"] for r in ok], [r["seconds"] for r in ok], "o-", label=kind, color=colour[kind])
        axes[1].plot([r["L"] for r in ok], [r["peak_mb"] for r in ok], "o-", label=kind, color=colour[kind])
        for r in train:
            if r["backbone"] == kind and r.get("oom"):
                axes[1].axvline(r["L"], ls=":", color=colour[kind], label=f"{kind}: OOM at L={r['L']}")
    for name in dict.fromkeys(r["backbone"] for r in steps):
        rs = [r for r in steps if r["backbone"] == name]
        axes[2].plot([r["t"] for r in rs], [r["ms"] for r in rs], "o--" if " " in name else "o-", label=name,
                     color=colour[name.split(" ")[0]])
    titles = [("training: s per trajectory", "trajectory length L"), ("training: peak memory added (MB)", "trajectory length L"),
              ("control: ms per step at batch 1", "time step t (history length)")]
    for ax, (title, xlabel) in zip(axes, titles):
        ax.set(xscale="log", yscale="log", title=title, xlabel=xlabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--kinds", nargs="+", default=["mamba2", "transformer", "lstm"], choices=["mamba2", "transformer", "lstm"])
    p.add_argument("--lengths", nargs="+", type=int, default=[100, 300, 1000, 3000, 10000])
    p.add_argument("--steps-at", nargs="+", type=int, default=[10, 100, 1000, 10000])
    p.add_argument("--d-model", type=int, default=256)
    p.add_argument("--n-layers", type=int, default=4)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="training passes per (backbone, L); the first is a warm-up")
    p.add_argument("--step-calls", type=int, default=20, help="steps per timed call")
    p.add_argument("--step-repeats", type=int, default=15, help="timed calls per t (median)")
    p.add_argument("--mem-limit-gb", type=float, default=16.0)
    p.add_argument("--compile", action="store_true", help="also time MTIL's compiled step (needs a C++ compiler)")
    p.add_argument("--plot", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--no-train", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny sizes, for the test suite")
    p.add_argument("--child", nargs=2, metavar=("KIND", "L"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        print(json.dumps(train_child(args.child[0], int(args.child[1]), args.d_model, args.n_layers, args.repeats,
                                     args.threads, args.mem_limit_gb)))
        return
    if args.quick:
        args.lengths, args.steps_at, args.d_model, args.n_layers = [16, 64], [2, 8], 32, 1
        args.repeats, args.step_calls, args.step_repeats, args.threads = 1, 2, 3, 1
    train = [] if args.no_train else train_rows(args)
    steps = step_rows(args)
    print(f"Backbones at d_model {args.d_model}, {args.n_layers} layers (BackboneConfig defaults otherwise); "
          f"{platform.processor() or platform.machine()}, {args.threads} thread(s), torch {torch.__version__}\n")
    print(tables(train, steps))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_name(args.json.name + ".tmp")
        tmp.write_text(json.dumps({"train": train, "step": steps, "d_model": args.d_model, "n_layers": args.n_layers,
                                   "threads": args.threads}, indent=1))
        os.replace(tmp, args.json)
    if args.plot:
        plot(train, steps, args.plot)


if __name__ == "__main__":
    main()
