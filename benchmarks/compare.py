"""MTIL against its baselines under the paper's protocol, through the real CLI.

Every (method, task) pair is trained with ``python -m mtil fit`` for each seed (the paper's 100, 200, 300), the
checkpoint with the minimum ``val/loss`` (Robomimic: the final one, as the paper and robomimic report) is
evaluated with ``python -m mtil evaluate`` over 50 seeded rollouts (the same episode seeds for every method), and
the table has the paper's shape: method | history | success per task (mean ± std over seeds, and the 95% Wilson
interval of all rollouts pooled), with the training time per run.
Every fit is an MLflow run nested under one parent run of the comparison (experiment ``compare``); at the end the
table (``comparison.md``) and a figure of it (``comparison.png``: bars, intervals and each seed; also in the work
directory) are logged to the parent run.

Resumable: finished runs are read back from ``<workdir>/runs.jsonl`` and skipped; a fit that was cut continues
from its ``last.ckpt`` (``--ckpt_path last``). The command of every run is printed before it starts. The fits
run in this process, importing the checkout's code as they go: to keep editing the checkout during a long
comparison, run it from a clone (``git clone . ../bench_code && python ../bench_code/benchmarks/compare.py ...``).

``--policy_set key=value`` (repeatable) evaluates each run's kept checkpoint once more with a policy's inference
settings changed (``evaluate --policy_set``; e.g. Diffusion Policy's ``scheduler=ddpm`` and ``inference_steps=100``):
a run trained before is evaluated, not trained again, and its row is a method of its own in the table.

    python benchmarks/compare.py --tasks memory_cue memory_sequence [--methods ...] [--seeds 100 200 300]
    python benchmarks/compare.py --table_from bench_compare/runs.jsonl [more/runs.jsonl ...] [--plot table.png]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent

# method -> (history length, {task: [config files relative to conf/, then extra arguments]})
MTIL_FULL = {"memory_cue": ["memory.yaml"], "memory_sequence": ["memory_sequence.yaml"],
             "act_cube_lowdim": ["act_lowdim.yaml"], "act_insertion_lowdim": ["act_insertion_lowdim.yaml"],
             "robomimic_lift": ["robomimic_lift.yaml"], "robomimic_can": ["robomimic_can.yaml"],
             "robomimic_square": ["robomimic_square.yaml"], "act_sequential_lowdim": ["act_sequential_lowdim.yaml"],
             **{f"robomimic_{t}_image": [f"robomimic_{t}_image.yaml"] for t in ("lift", "can", "square")},
             "act_cube_image": ["act_cpu.yaml"], "act_insertion_image": ["act_insertion_cpu.yaml"],
             "act_sequential_image": ["act_sequential_cpu.yaml"]}


def mtil_variant(variant: str, extra: list[str] | None) -> dict[str, list[str]]:
    """An MTIL ablation: its own configs (``memory_<variant>.yaml``, ``act_sequential_lowdim_<variant>.yaml``) on
    the memory tasks; elsewhere MTIL full's config with ``extra`` (None: the memory tasks only)."""
    out = {task: [*configs, *extra] for task, configs in MTIL_FULL.items()} if extra is not None else {}
    out["memory_cue"] = [f"memory_{variant}.yaml"]
    out["memory_sequence"] = [f"memory_{variant}.yaml", "memory_sequence.yaml"]
    out["act_sequential_lowdim"] = [f"act_sequential_lowdim_{variant}.yaml"]
    return out


def baseline(prefix: str, cpu: bool = True) -> dict[str, list[str]]:
    """A baseline's configs in conf/baselines/ (CPU sizes where the paper's size does not train here)."""
    size = "_cpu" if cpu else ""
    return {"memory_cue": [f"baselines/memory_{prefix}.yaml"], "memory_sequence": [f"baselines/memory_sequence_{prefix}.yaml"],
            "act_cube_lowdim": [f"baselines/act_lowdim_{prefix}{size}.yaml"],
            "act_sequential_lowdim": [f"baselines/act_sequential_lowdim_{prefix}{size}.yaml"],
            "act_insertion_lowdim": [f"baselines/act_insertion_lowdim_{prefix}{size}.yaml"],
            **{f"robomimic_{t}": [f"baselines/robomimic_{t}_{prefix}{size if prefix == 'dp' else ''}.yaml"]
               for t in ("lift", "can", "square")},
            # images: ACT sim at the CPU image setting (act_cpu.yaml's region); Robomimic ACT at its small-CNN size, DP
            # at the paper's (ResNet-18)
            "act_cube_image": [f"baselines/act_{prefix}{size}.yaml"],
            "act_insertion_image": [f"baselines/act_insertion_{prefix}{size}.yaml"],
            "act_sequential_image": [f"baselines/act_sequential_{prefix}{size}.yaml"],
            **{f"robomimic_{t}_image": [f"baselines/robomimic_{t}_image_{prefix}.yaml"] for t in ("lift", "can", "square")}}


METHODS: dict[str, tuple[str, dict[str, list[str]]]] = {
    "MTIL full (Mamba-2)": ("full", MTIL_FULL),
    "MTIL 10-step window": ("10", mtil_variant("window10", ["--model.history", "window=10"])),
    "MTIL Markovian": ("1", mtil_variant("markov", None)),
    "Transformer full": ("full", mtil_variant("transformer", ["--model.backbone.kind", "transformer"])),
    "LSTM full": ("full", mtil_variant("lstm", None)),
    "ACT": ("1", baseline("act")),
    "Diffusion Policy": ("2", baseline("dp")),
}
TASKS = list(next(iter(METHODS.values()))[1])
FINAL_CHECKPOINT = {t for t in TASKS if t.startswith("robomimic_")}  # the paper's Robomimic protocol: the last epoch
SLUG = {"MTIL full (Mamba-2)": "mtil", "MTIL 10-step window": "mtil-w10", "MTIL Markovian": "mtil-markov",
        "Transformer full": "transformer", "LSTM full": "lstm", "ACT": "act", "Diffusion Policy": "dp"}


def fit_argv(method: str, task: str, seed: int, tag: str, parent: str | None, quick: list[str]) -> list[str]:
    argv = ["fit"]
    for item in METHODS[method][1][task]:
        argv += ["--config", str(REPO / "conf" / item)] if item.endswith(".yaml") else [item]
    # the data directory is shared by all methods of a task (generated once); checkpoints are per run
    argv += ["--seed_everything", str(seed), "--trainer.enable_progress_bar", "false",
             "--trainer.enable_model_summary", "false", "--checkpoint.root_dir", f"checkpoints/{tag}",
             "--trainer.logger.init_args.experiment_name", "compare",
             "--trainer.logger.init_args.run_name", tag, "--trainer.callbacks.every_n_epochs", "0",
             "--trainer.callbacks.episodes", "10", *quick]
    if parent:
        argv += ["--trainer.logger.init_args.tags", json.dumps({"mlflow.parentRunId": parent, "mtil.compare.method": method,
                                                                 "mtil.compare.task": task})]
    return argv


def parent_run(work: Path, tasks: list[str], methods: list[str], seeds: list[int]) -> str:
    """The comparison's MLflow parent run (created once, its id kept in the work directory)."""
    import mlflow

    from mtil.tracking import prepare_store, resolve_tracking_uri

    marker = work / "parent_run.txt"
    if marker.exists():
        return marker.read_text().strip()
    uri = resolve_tracking_uri()
    prepare_store(uri)
    client = mlflow.MlflowClient(uri)
    exp = client.get_experiment_by_name("compare")
    exp_id = exp.experiment_id if exp else client.create_experiment("compare")
    run = client.create_run(exp_id, run_name=f"compare-{time.strftime('%Y%m%d-%H%M%S')}", tags={"mtil.kind": "compare"})
    for k, v in {"tasks": tasks, "methods": methods, "seeds": seeds}.items():
        client.log_param(run.info.run_id, k, json.dumps(v)[:500])
    marker.write_text(run.info.run_id)
    return run.info.run_id


def wilson(k: int, n: int) -> tuple[float, float]:
    if not n:
        return (math.nan, math.nan)
    z, p = 1.959964, k / n
    denom = 1 + z * z / n
    centre, half = (p + z * z / (2 * n)) / denom, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(centre - half, 0.0), min(centre + half, 1.0)


def label(row: dict) -> str:
    """The table's name for a row: its method, with the inference settings it was evaluated with, if any."""
    settings = row.get("policy_overrides") or {}
    return row["method"] + (f" ({', '.join(f'{k}={v}' for k, v in settings.items())})" if settings else "")


def labels(rows: list[dict]) -> list[tuple[str, str]]:
    """(label, method) of every kind of row, in the order of ``METHODS``."""
    return sorted({(label(r), r["method"]) for r in rows}, key=lambda lm: (list(METHODS).index(lm[1]), lm[0]))


def cell(got: list[dict]) -> dict[str, Any]:
    """One method on one task over its seeds: each seed's success rate, their mean and spread, and the 95% Wilson
    interval of all rollouts pooled (``k`` successes of ``n``)."""
    rates = [r["success"] for r in got]
    k, n = sum(r["successes"] for r in got), sum(r["completed"] for r in got)
    lo, hi = wilson(k, n)
    return {"rates": rates, "seeds": [r["seed"] for r in got], "mean": statistics.mean(rates),
            "std": statistics.stdev(rates) if len(rates) > 1 else None, "k": k, "n": n, "lo": lo, "hi": hi}


def by_cell(rows: list[dict]) -> tuple[list[str], dict[tuple[str, str], list[dict]]]:
    """The tasks run, in the order of ``TASKS``, and the rows of each (method label, task) that has any."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((label(r), r["task"]), []).append(r)
    ran = {task for _, task in groups}
    return [t for t in TASKS if t in ran], groups


def table(rows: list[dict]) -> str:
    tasks, groups = by_cell(rows)
    out = ["| method | history | " + " | ".join(tasks) + " | train time / run |",
           "|---|---|" + "---:|" * (len(tasks) + 1)]
    for name, m in labels(rows):
        cells, times = [], []
        for t in tasks:
            got = groups.get((name, t))
            if not got:
                cells.append("—")
                continue
            c = cell(got)
            # one seed has no spread to report: say which seed it is instead
            spread, count = (f" ± {100 * c['std']:.1f}", f"n={len(got)}") if c["std"] is not None else ("", f"n=1: seed {c['seeds'][0]}")
            cells.append(f"{100 * c['mean']:.1f}%{spread} ({count}; CI {100 * c['lo']:.0f}–{100 * c['hi']:.0f}%)")
            whole = [r["train_s"] for r in got if not r.get("resumed", "--ckpt_path" in r.get("fit", []))]  # a resumed fit's time is only its last part
            peaks = [r["peak_memory_gb"] for r in got if r.get("peak_memory_gb")]
            memory = f", peak {max(peaks):.1f} GB" if peaks else ""
            named = f"{t}: " if len(tasks) > 1 else ""  # which task each time is of, in a table of several
            times.append(named + (f"{statistics.mean(whole):.0f} s" if whole else "—") + memory)
        out.append(f"| {name} | {METHODS[m][0]} | " + " | ".join(cells) + f" | {'; '.join(times)} |")
    return "\n".join(out)


def plot(rows: list[dict], path: Path) -> dict[tuple[str, str], dict[str, Any]]:
    """The table as a figure, written to ``path`` (PNG, atomically): per task a group of bars, one per method, the
    mean success over seeds, with the pooled 95% interval as a line and each seed's rate as a dot; where a method
    has no run on a task, "not run" instead of a bar. Returns what was drawn: {(method label, task): ``cell``}."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from mtil.files import atomic_write_bytes

    tasks, groups = by_cell(rows)
    names = [name for name, _ in labels(rows)]
    drawn = {key: cell(got) for key, got in groups.items()}
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(2.0 + 1.3 * len(tasks) * max(1.0, len(names) / 5), 4.2))
    for j, name in enumerate(names):
        colour = f"C{j % 10}"
        for i, t in enumerate(tasks):
            x, c = i - 0.4 + width * (j + 0.5), drawn.get((name, t))
            if c is None:  # no run: say so, not an empty place that reads as 0%
                ax.text(x, 1, "not run", rotation=90, ha="center", va="bottom", fontsize=6, color="grey")
                continue
            ax.bar(x, 100 * c["mean"], width * 0.9, color=colour)
            ax.vlines(x, 100 * c["lo"], 100 * c["hi"], color="k", lw=1)
            ax.plot([x] * len(c["rates"]), [100 * v for v in c["rates"]], "o", ms=2.5, color="k", markerfacecolor=colour)
            if c["mean"] < 0.05:  # a bar too short to see: its value above the interval
                ax.text(x, 100 * c["hi"] + 1, f"{100 * c['mean']:.0f}%", ha="center", va="bottom", fontsize=6)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20, ha="right")
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_title("mean over seeds (bars), pooled 95% interval (lines), each seed (dots)", fontsize=9)
    handles = [Patch(color=f"C{j % 10}", label=name) for j, name in enumerate(names)]
    ax.legend(handles=handles, fontsize=7, ncol=min(3, len(names)), loc="lower left", bbox_to_anchor=(0, 1.08),
              frameon=False)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return drawn


def stage_table(rows: list[dict], task: str) -> str:
    """The paper's sequential-insertion table: success of each stage (reached in order) and overall, mean ± std
    over seeds, for every method run on ``task``; and the failures' most common reasons."""
    got = [r for r in rows if r["task"] == task and r.get("stage_success")]
    if not got:
        return ""
    n_stages = max(len(r["stage_success"]) for r in got)
    out = [f"{task}: stage success (reached in order), mean ± std over seeds",
           "| method | history | " + " | ".join(f"stage {i + 1}" for i in range(n_stages)) + " | overall | most common failure |",
           "|---|---|" + "---:|" * (n_stages + 1) + "---|"]
    for name, m in labels(got):
        runs = [r for r in got if label(r) == name]
        cells = []
        for vals in [[r["stage_success"][i] for r in runs] for i in range(n_stages)] + [[r["success"] for r in runs]]:
            spread = f" ± {100 * statistics.stdev(vals):.0f}" if len(vals) > 1 else ""  # the row's name says n=1
            cells.append(f"{100 * statistics.mean(vals):.0f}%{spread}")
        reasons: dict[str, int] = {}
        for r in runs:
            for reason, n in (r.get("failures") or {}).items():
                reasons[reason] = reasons.get(reason, 0) + n
        worst = max(reasons.items(), key=lambda kv: kv[1]) if reasons else None
        cells.append(f"{worst[0]} ({worst[1]} of {sum(r['completed'] for r in runs)})" if worst else "—")
        out.append(f"| {name} (n={len(runs)}) | {METHODS[m][0]} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def evaluated(evaluate: Any, row: dict, tag: str, episodes: int, settings: dict, log: Path) -> dict:
    """``row`` (a run's method, task, seed, fit and kept checkpoint) with the results of ``python -m mtil evaluate``
    on its checkpoint over ``episodes`` rollouts from episode seed 0, ``settings`` its ``--policy_set``; appended
    to ``log``."""
    eval_argv = ["--ckpt_path", row["checkpoint"], "--episodes", str(episodes), "--seed", "0", "--output", f"eval/{tag}.json"]
    eval_argv += [x for k, v in settings.items() for x in ("--policy_set", f"{k}={v}")]
    print(f"  python -m mtil evaluate {shlex.join(eval_argv)}", flush=True)
    summary = evaluate(eval_argv)
    row = {**row, "success": summary["success_rate"],
           "successes": sum(1 for e in summary["episodes_detail"] if e["success"] and not e["error"]),
           "completed": summary["completed"], "errors": summary["errors"], "stage_success": summary["stage_success"],
           "failures": summary.get("failures", {}), "policy_overrides": settings, "eval_s": round(summary["seconds"], 1),
           "evaluate": ["python", "-m", "mtil", "evaluate", *eval_argv]}
    from mtil.files import append_line

    append_line(log, json.dumps(row))
    return row


def read_runs(files: list[str]) -> list[dict]:
    """The rows of every ``runs.jsonl`` in ``files``, pooled. A run (its label, task and seed) held twice would be
    counted twice in the table, so that stops with the files and line numbers of both."""
    rows, seen = [], {}
    for name in files:
        path = Path(name)
        if not path.is_file():
            raise SystemExit(f"{path}: no such file")
        for n, line in enumerate(path.read_text().splitlines(), 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                key = (label(row), row["task"], row["seed"])
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise SystemExit(f"{path}:{n}: not a compare.py run ({type(e).__name__}: {e})") from None
            if key in seen:
                raise SystemExit(f"{key[0]} on {key[1]}, seed {key[2]}, is in both {seen[key]} and "
                                 f"{path}:{n}; keep one of them")
            seen[key] = f"{path}:{n}"
            rows.append(row)
    return rows


def report(rows: list[dict]) -> str:
    """The table, and the stage table of every task with stages."""
    staged = [t for t in TASKS if any(len(r.get("stage_success") or []) > 1 for r in rows if r["task"] == t)]
    return "\n\n".join([table(rows), *(stage_table(rows, t) for t in staged)])


def log_report(parent: str, text: str, figure: Path) -> None:
    """The table (``comparison.md``) and its figure as artifacts of the comparison's MLflow parent run, which is
    then marked finished."""
    import mlflow

    from mtil.tracking import resolve_tracking_uri

    uri = resolve_tracking_uri()
    client = mlflow.MlflowClient(uri)
    client.log_text(parent, text + "\n", "comparison.md")
    client.log_artifact(parent, str(figure))
    client.set_terminated(parent)  # FINISHED in the UI; a later call on the same work directory logs to it again
    print(f"\nplot: {figure}; table and plot logged to MLflow run {parent} ({uri})", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["memory_cue", "memory_sequence"], choices=TASKS)
    p.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    p.add_argument("--seeds", type=int, nargs="+", default=[100, 200, 300])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--workdir", default="bench_compare")
    p.add_argument("--quick", nargs=argparse.REMAINDER, default=[],
                   help="extra fit arguments for every run (e.g. --trainer.max_epochs 2 for a smoke test); last")
    p.add_argument("--policy_set", action="append", default=[], metavar="KEY=VALUE",
                   help="also evaluate every run's kept checkpoint with this inference setting (repeatable), e.g. "
                        "scheduler=ddpm; runs trained before are evaluated, not trained again")
    p.add_argument("--table_from", nargs="+", metavar="RUNS_JSONL",
                   help="print the table of one or more runs.jsonl files (rows pooled) and exit")
    p.add_argument("--plot", metavar="PNG", help="with --table_from: also draw the table as a figure (bars with "
                   "intervals and seeds) to this file; a comparison run always draws <workdir>/comparison.png")
    args = p.parse_args()
    sys.path.insert(0, str(REPO))
    if args.plot and not args.table_from:
        p.error("--plot goes with --table_from (a comparison run draws <workdir>/comparison.png and logs it)")
    if args.table_from:
        rows = read_runs(args.table_from)
        print(report(rows))
        if args.plot and rows:
            plot(rows, Path(args.plot))
            print(f"\nplot: {args.plot}")
        return
    work = Path(args.workdir).resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.chdir(work)
    from mtil.allocator import configure_allocator

    note = configure_allocator()  # MTIL_MALLOC, as `python -m mtil` applies it
    if note:
        print(note, flush=True)
    from callbacks.memory import PeakMemory
    from mtil.checkpoints import newest_run
    from mtil.verbs.config import cli_main
    from mtil.verbs.evaluate import main as evaluate, parse_sets

    settings = parse_sets(args.policy_set, "--policy_set")
    log = work / "runs.jsonl"
    done = read_runs([str(log)]) if log.exists() else []
    finished = {(r["method"], r["task"], r["seed"]) for r in done if not r.get("policy_overrides")}
    todo = [(m, t, s) for t in args.tasks for m in args.methods for s in args.seeds if t in METHODS[m][1]]
    parent = parent_run(work, args.tasks, args.methods, args.seeds)
    print(f"compare: {len(todo)} runs ({len([x for x in todo if x in finished])} already done) in {work}; "
          f"MLflow parent run {parent}; {platform.node()}, {os.cpu_count()} CPUs", flush=True)
    t_start, n_run = time.monotonic(), 0
    remaining = [x for x in todo if x not in finished]
    for i, (method, task, seed) in enumerate(remaining):
        tag = f"{task}-{SLUG[method]}-s{seed}"
        argv = fit_argv(method, task, seed, tag, parent, args.quick)
        try:
            newest_run(Path("checkpoints") / tag)
            argv += ["--ckpt_path", "last"]  # a cut run continues from its last.ckpt
        except FileNotFoundError:
            pass  # never started, or stopped before its first checkpoint: from the start
        print(f"\n[{i + 1}/{len(remaining)}] {method} on {task}, seed {seed}\n  python -m mtil {shlex.join(argv)}", flush=True)
        t0 = time.perf_counter()
        cli = cli_main(argv)
        train_s = time.perf_counter() - t0
        ckpt = cli.trainer.checkpoint_callback
        meter = next((cb for cb in cli.trainer.callbacks if isinstance(cb, PeakMemory)), None)
        best = ckpt.last_model_path if task in FINAL_CHECKPOINT else ckpt.best_model_path
        row = evaluated(evaluate, {"method": method, "task": task, "seed": seed, "train_s": train_s,
                                   "peak_memory_gb": round(meter.peak_bytes / 1e9, 2) if meter else None,
                                   "resumed": "--ckpt_path" in argv, "checkpoint": best,
                                   "fit": ["python", "-m", "mtil", *argv]}, tag, args.episodes, {}, log)
        done.append(row)
        n_run += 1
        per = (time.monotonic() - t_start) / n_run
        print(f"  success {row['success']:.1%}, trained in {train_s:.0f} s; "
              f"elapsed {time.monotonic() - t_start:.0f} s, ETA {per * (len(remaining) - i - 1):.0f} s", flush=True)
    key, wanted = (lambda r: (r["method"], r["task"], r["seed"])), set(todo)
    if settings:  # the kept checkpoints once more, with the inference settings changed
        with_settings = {key(r) for r in done if r.get("policy_overrides") == settings}
        again = [r for r in done if key(r) in wanted - with_settings and not r.get("policy_overrides")]
        for i, base in enumerate(again):
            print(f"\n[{i + 1}/{len(again)}] {label({**base, 'policy_overrides': settings})} on {base['task']}, "
                  f"seed {base['seed']}: the kept checkpoint of the run above, evaluated again", flush=True)
            tag = f"{base['task']}-{SLUG[base['method']]}-s{base['seed']}-" + "-".join(f"{k}{v}" for k, v in settings.items())
            keep = ("method", "task", "seed", "train_s", "peak_memory_gb", "resumed", "checkpoint", "fit")
            row = evaluated(evaluate, {k: base.get(k) for k in keep}, tag, args.episodes, settings, log)
            done.append(row)
            print(f"  success {row['success']:.1%}", flush=True)
    ran = [r for r in done if key(r) in wanted and r.get("policy_overrides", {}) in ({}, settings)]
    text = report(ran)
    print("\n" + text)
    if ran:
        plot(ran, work / "comparison.png")
        log_report(parent, text, work / "comparison.png")


if __name__ == "__main__":
    main()
