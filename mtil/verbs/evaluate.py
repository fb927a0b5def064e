"""``python -m mtil evaluate``: closed-loop rollouts of a checkpoint outside training.

The environment is rebuilt from the data module recorded in the checkpoint (``--set key=value`` overrides its
arguments, e.g. ``--set delay=40``); the policy carries its own normalisation, and ``--policy_set key=value``
changes one of its inference settings (Diffusion Policy's sampler: ``--policy_set scheduler=ddpm --policy_set
inference_steps=100``). Prints a summary with a 95% confidence interval, writes it as JSON (``--output``), and logs
it to MLflow as a child of the training run.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any, Literal, Optional

import yaml

from datamodules.base import instantiate
from mtil.checkpoints import load_checkpoint, resolve_ckpt_path
from mtil.files import write_json
from mtil.baselines import load_module
from mtil.rollout import control_aggregation, episode_seeds, run_episodes_parallel, summarize
from mtil.tracking import CKPT_RUN_KEY, resolve_tracking_uri, ui_hint
from mtil.verbs.config import namespace_spec, verb_config
from mtil.video import write_video


def parse_sets(pairs: list[str], flag: str = "--set") -> dict[str, Any]:
    out = {}
    for pair in pairs:
        if "=" not in pair:
            raise SystemExit(f"error: {flag} expects key=value, got {pair!r}")
        k, v = pair.split("=", 1)
        out[k] = yaml.safe_load(v)
    return out


def arguments(parser: Any) -> None:
    parser.add_argument("--ckpt_path", type=str, default=None, help="checkpoint file, 'last', or an MLflow run id")
    parser.add_argument("--checkpoint_root", type=str, default="checkpoints", help="where 'last' and run ids are looked up")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0, help="seed from which the episode seeds are drawn")
    parser.add_argument("--output", type=str, default=None, help="write the summary as JSON here")
    parser.add_argument("--aggregation", type=Optional[Literal["temporal", "chunk"]], default=None,
                        help="default: the policy's own (ACT, MTIL: temporal; Diffusion Policy: chunk)")
    parser.add_argument("--m", type=Optional[float], default=None, help="temporal ensembling weight exp(-m*i) (default 0.01)")
    parser.add_argument("--query_every", type=Optional[int], default=None, help="chunk mode: steps between queries (default K)")
    parser.add_argument("--max_steps", type=Optional[int], default=None)
    parser.add_argument("--num_workers", type=int, default=0)
    parser.add_argument("--timeout_s", type=float, default=3600.0)
    parser.add_argument("--video", action="store_true", help="record the first episode")
    parser.add_argument("--no_mlflow", action="store_true", help="do not log to MLflow")
    # read before parsing (split_argv); listed here for --help
    parser.add_argument("--set", type=Optional[str], default=None, metavar="KEY=VALUE",
                        help="change an argument of the checkpoint's data module (repeatable), e.g. delay=40")
    parser.add_argument("--policy_set", type=Optional[str], default=None, metavar="KEY=VALUE",
                        help="change an inference setting of the policy (repeatable), e.g. inference_steps=100")


def split_argv(argv: list[str]) -> tuple[list[str], dict[str, list[str]], dict[str, str]]:
    """(the other arguments, the ``--set`` and ``--policy_set`` pairs, {"ckpt_path", "checkpoint_root"} as given):
    the checkpoint has to be read before the config is parsed, since its data module is the config's base."""
    rest, sets, found = [], {"--set": [], "--policy_set": []}, {"checkpoint_root": "checkpoints"}
    it = iter(argv)
    for a in it:
        name, eq, value = a.partition("=")
        if name in ("--set", "--policy_set", "--ckpt_path", "--checkpoint_root"):
            value = value if eq else next(it, "")
            if name in sets:
                sets[name].append(value)
            else:
                found[name[2:]] = value
        else:
            rest.append(a)
    return rest, sets, found


def data_section(ckpt: dict[str, Any], path: str) -> dict[str, Any]:
    """The data module recorded in a checkpoint as a ``{class_path, init_args}`` config section."""
    hp = dict(ckpt.get("datamodule_hyper_parameters") or {})
    class_path = hp.pop("_class_path", None)
    hp.pop("_instantiator", None)
    if not class_path:
        raise SystemExit(f"error: {path} records no data module; it was not trained through `python -m mtil fit`")
    return {"class_path": class_path, "init_args": hp}


def run_uri(ckpt: dict[str, Any]) -> str:
    """The store an evaluation is logged to: $MLFLOW_TRACKING_URI, else the training run's, else ./mlflow.db."""
    info = ckpt.get(CKPT_RUN_KEY) or {}
    return os.environ.get("MLFLOW_TRACKING_URI") or info.get("tracking_uri") or resolve_tracking_uri()


def log_to_mlflow(ckpt: dict[str, Any], summary: dict[str, Any], args: Any, video: Path | None) -> str | None:
    """A child run of the training run (or a run in ``mtil_evaluate``) holding the summary."""
    import mlflow

    info = ckpt.get(CKPT_RUN_KEY) or {}
    uri = run_uri(ckpt)
    client = mlflow.MlflowClient(uri)
    parent = info.get("run_id")
    if parent:
        exp_id = client.get_run(parent).info.experiment_id
    else:
        exp = client.get_experiment_by_name("mtil_evaluate")
        exp_id = exp.experiment_id if exp else client.create_experiment("mtil_evaluate")
    tags = {"mtil.kind": "evaluate", "mtil.checkpoint": str(args.ckpt_path)}
    if parent:
        tags["mlflow.parentRunId"] = parent
    settings = "".join(f"-{k}={v}" for k, v in summary["policy_overrides"].items())  # told apart in the run list
    run = client.create_run(exp_id, run_name=f"evaluate-{Path(args.ckpt_path).stem}{settings}", tags=tags)
    rid = run.info.run_id
    agg = summary["aggregation"]
    for k, v in {"episodes": args.episodes, "seed": args.seed, "aggregation": agg["mode"], "m": agg["m"],
                 "query_every": agg["query_every"], "overrides": json.dumps(summary["overrides"]),
                 "policy_overrides": json.dumps(summary["policy_overrides"])}.items():
        client.log_param(rid, k, str(v))
    client.log_metric(rid, "eval/errors", summary["errors"])
    client.log_metric(rid, "eval/completed", summary["completed"])
    if summary["completed"]:  # no success metric from errored episodes
        client.log_metric(rid, "eval/success_rate", summary["success_rate"])
        client.log_metric(rid, "eval/success_ci95_low", summary["success_ci95"][0])
        client.log_metric(rid, "eval/success_ci95_high", summary["success_ci95"][1])
        client.log_metric(rid, "eval/mean_return", summary["mean_return"])
        client.log_metric(rid, "eval/mean_length", summary["mean_length"])
    for i, v in enumerate(summary["stage_success"]):
        client.log_metric(rid, f"eval/stage_{i}_success", v)
    for k, v in summary.items():
        if k.endswith("_success_rate") and k != "success_rate":
            client.log_metric(rid, f"eval/{k}", v)
    client.log_dict(rid, summary, "evaluation.json")
    if video is not None:
        client.log_artifact(rid, str(video), "rollouts")
    client.set_terminated(rid, "FINISHED" if not summary["errors"] else "FAILED")
    if parent and summary["completed"]:
        client.set_tag(parent, "mtil.last_eval_success_rate", f"{summary['success_rate']:.4f}")
    print(f"run        {run.info.run_name} ({rid})\nopen       {ui_hint(uri, exp_id, rid)}")
    return rid


def main(argv: list[str] | None = None) -> dict[str, Any]:
    rest, set_pairs, given = split_argv(list(argv or []))
    overrides = parse_sets(set_pairs["--set"])
    policy_overrides = parse_sets(set_pairs["--policy_set"], "--policy_set")
    ckpt, pre = None, ["--checkpoint_root", given["checkpoint_root"]]
    if given.get("ckpt_path") and "--print_config" not in rest:
        path = resolve_ckpt_path(given["ckpt_path"], given["checkpoint_root"])
        ckpt = load_checkpoint(path)
        # the checkpoint's data module first; a --config, --data.* or --set given here overrides it
        pre += ["--ckpt_path", str(path), "--data", json.dumps(data_section(ckpt, str(path)), default=str)]
    sets = [x for k, v in overrides.items() for x in (f"--data.init_args.{k}", json.dumps(v))]
    _, args = verb_config("evaluate", [*pre, *rest, *sets], arguments)
    if ckpt is None:
        raise SystemExit("error: python -m mtil evaluate: --ckpt_path is required (a file, 'last' or an MLflow run id)")
    path = Path(args.ckpt_path)
    dm = instantiate(namespace_spec(args.data), "data")
    factory = dm.env_factory()
    if factory is None:
        raise SystemExit(f"error: {type(dm).__name__} (from {path}) has no simulator to evaluate in")
    try:  # refused above if unsafe
        module = load_module(path, ckpt, "cpu", policy_overrides)
    except ValueError as e:
        if not policy_overrides:
            raise
        raise SystemExit(f"error: --policy_set: {e}") from None
    agg = control_aggregation(module.policy)  # the policy's own, with what the command line gives on top
    if args.aggregation:  # a mode given here brings its own query_every (default K)
        agg = replace(agg, mode=args.aggregation, query_every=args.query_every)
    elif args.query_every is not None:
        agg = replace(agg, query_every=args.query_every)
    if args.m is not None:
        agg = replace(agg, m=args.m)
    t0 = time.monotonic()
    results, frames = run_episodes_parallel(
        module.policy, factory, episode_seeds(args.seed, args.episodes), agg, args.max_steps,
        args.num_workers, args.timeout_s, record_first=args.video, progress=f"evaluate ({args.episodes} episodes)",
    )
    summary = summarize(results)
    summary.update({"checkpoint": str(path), "seconds": time.monotonic() - t0, "seed": args.seed,
                    "aggregation": vars(agg), "data_module": type(dm).__name__, "overrides": overrides,
                    "policy_overrides": policy_overrides})
    print(describe_summary(path, summary))
    with tempfile.TemporaryDirectory() as tmp:
        video = None
        if frames and len(frames) > 1:
            try:
                video = write_video(Path(tmp) / "episode_0.mp4", frames)
            except Exception as e:  # noqa: BLE001 - the numbers matter more than the video
                print(f"warning: could not write the video ({type(e).__name__}: {e})")
        if not args.no_mlflow:
            summary["mlflow_run_id"] = log_to_mlflow(ckpt, summary, args, video)
    if args.output:
        write_json(args.output, summary)
    if summary["errors"]:
        first = summary["error_messages"][0] if summary["error_messages"] else "unknown error"
        raise SystemExit(f"error: {summary['errors']} of {summary['episodes']} episodes errored (the simulator, not "
                         f"the policy); the first: {first}")
    return summary


def describe_summary(path: Path, s: dict[str, Any]) -> str:
    """One line: the success over the episodes that ran to the end, and the errors apart."""
    if not s["completed"]:
        return f"{path}: no result: all {s['episodes']} episodes errored; {s['seconds']:.1f} s"
    lo, hi = s["success_ci95"]
    extra = "".join(f"{k}: {v:.1%}; " for k, v in s.items() if k.endswith("_success_rate") and k != "success_rate")
    return (f"{path}: success {s['success_rate']:.1%} (95% CI {lo:.1%}-{hi:.1%}) over {s['completed']} completed episodes; "
            f"{extra}stages {[round(x, 3) for x in s['stage_success']]}; mean return {s['mean_return']:.3f}; "
            f"mean length {s['mean_length']:.1f}; errors {s['errors']} of {s['episodes']}; {s['seconds']:.1f} s"
            + "".join(f"\n  failed {n}x: {reason}" for reason, n in s.get("failures", {}).items()))
