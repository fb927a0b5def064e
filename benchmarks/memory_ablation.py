"""The paper's history ablation on the memory tasks, through the real CLI.

Trains each config (MTIL full, 10-step window, Markovian, Transformer, LSTM) on the same demonstrations with
several seeds, on both task variants, evaluates the best checkpoint (minimum val/loss) over 50 seeded episodes
with ``python -m mtil evaluate``, and prints a Markdown table of success rates (mean ± std over seeds) with the
training time per run.

    python benchmarks/memory_ablation.py [--seeds 0 1 2] [--episodes 50] [--workdir bench_memory]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CONFIGS = {
    "MTIL full (Mamba-2)": "memory.yaml",
    "MTIL 10-step window": "memory_window10.yaml",
    "MTIL Markovian (window 1)": "memory_markov.yaml",
    "Transformer full": "memory_transformer.yaml",
    "LSTM full": "memory_lstm.yaml",
}
VARIANTS = {"cue": [], "sequence": ["memory_sequence.yaml"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workdir", default="bench_memory")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--configs", nargs="+", default=list(CONFIGS))
    p.add_argument("--table_from", help="print the table from a runs.jsonl written by an earlier (maybe cut) run")
    args = p.parse_args()
    if args.table_from:
        rows = [json.loads(line) for line in Path(args.table_from).read_text().splitlines() if line.strip()]
        table({}, rows, args)
        return
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.chdir(work)
    sys.path.insert(0, str(REPO))
    from mtil.cli import cli_main
    from mtil.files import append_line
    from mtil.verbs.evaluate import main as evaluate

    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    log = work / "runs.jsonl"
    for variant in args.variants:
        for name in args.configs:
            for seed in args.seeds:
                configs = [CONFIGS[name], *VARIANTS[variant]]
                argv = ["fit"]
                for c in configs:
                    argv += ["--config", str(REPO / "conf" / c)]
                tag = f"{variant}-{Path(CONFIGS[name]).stem}-s{seed}"
                argv += [
                    "--seed_everything", str(seed), "--trainer.enable_progress_bar", "false",
                    "--trainer.enable_model_summary", "false", "--checkpoint.root_dir", f"checkpoints/{tag}",
                    "--trainer.logger.init_args.experiment_name", "memory_ablation",
                    "--trainer.logger.init_args.run_name", tag,
                    "--trainer.callbacks.every_n_epochs", "0", "--trainer.callbacks.episodes", "10",
                ]
                t0 = time.perf_counter()
                cli = cli_main(argv)
                train_s = time.perf_counter() - t0
                best = cli.trainer.checkpoint_callback.best_model_path
                summary = evaluate(["--ckpt_path", best, "--episodes", str(args.episodes), "--seed", "0",
                                    "--output", f"eval/{tag}.json"])
                results.setdefault((variant, name), []).append((summary["success_rate"], train_s))
                append_line(log, json.dumps({"variant": variant, "config": name, "seed": seed, "success": summary["success_rate"],
                                             "stage_success": summary["stage_success"], "train_s": train_s}))
                print(f"[{tag}] success {summary['success_rate']:.2f}, trained in {train_s:.0f} s", flush=True)

    table(results, [], args)


def table(results: dict, rows: list[dict], args: argparse.Namespace) -> None:
    import torch

    for r in rows:
        results.setdefault((r["variant"], r["config"]), []).append((r["success"], r["train_s"]))
    variants = [v for v in VARIANTS if any(k[0] == v for k in results)]
    configs = [c for c in CONFIGS if any(k[1] == c for k in results)]
    n_seeds = max(len(v) for v in results.values())
    print(f"\n# memory ablation: {platform.machine()} ({os.cpu_count()} CPUs), torch {torch.__version__}; "
          f"up to {n_seeds} seeds, {args.episodes} evaluation episodes each; best checkpoint by val/loss\n")
    print("| config | " + " | ".join(f"{v}: success" for v in variants) + " | train time / run |")
    print("|---|" + "---:|" * (len(variants) + 1))
    for name in configs:
        cells, times = [], []
        for variant in variants:
            runs = results.get((variant, name), [])
            rates = [r for r, _ in runs]
            times += [t for _, t in runs]
            if not rates:
                cells.append("not run")
                continue
            sd = statistics.stdev(rates) if len(rates) > 1 else 0.0
            cells.append(f"{100 * statistics.mean(rates):.1f}% ± {100 * sd:.1f} (n={len(rates)})")
        print(f"| {name} | " + " | ".join(cells) + f" | {statistics.mean(times):.0f} s |")


if __name__ == "__main__":
    main()
