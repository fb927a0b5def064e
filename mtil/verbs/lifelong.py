"""``python -m mtil lifelong``: LIBERO's lifelong protocol (``mtil.lifelong.protocol``) from a config.

    python -m mtil lifelong --config conf/libero_long.yaml [--lifelong.strategy sequential] [--trainer.max_epochs 50]

The config is a ``fit`` config whose data module serves a task sequence (``LiberoDataModule``,
``MultiTaskDataModule``) plus a ``lifelong:`` section (``LifelongConfig``; ``--lifelong.KEY VALUE`` overrides
it). It is parsed by the same parser as ``fit``; every task's trainer and module are built from it.
``--ckpt_path last`` continues a protocol that crashed at task k at task k (the state after each finished
task is kept under ``<checkpoint.root_dir>/lifelong/<parent run id>/``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Optional

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException

from callbacks.rollout import RolloutCallback
from mtil.lifelong.config import LifelongConfig
from mtil.lifelong.protocol import STATE_FILE, run
from mtil.verbs.config import SIGTERM_STATUS, cli_main, expand_base_configs, verb_config


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return {}
    argv = expand_base_configs(argv)
    if "--print_config" in argv:  # the config as every task's fit gets it (the probe below has no logger)
        verb_config("lifelong", argv, arguments)
    # the data module that serves the task sequence, built once; a bad key or value stops here in one line
    probe, parsed = verb_config("lifelong", [*argv, "--trainer.logger", "false"], arguments, instantiate=True)
    try:
        cfg = LifelongConfig(**vars(parsed.lifelong))
    except ValueError as e:
        raise SystemExit(f"error: python -m mtil lifelong: {e}") from e
    state_dir = Path(parsed.checkpoint.root_dir) / "lifelong"
    resume = resolve_state(parsed.ckpt_path, state_dir) if parsed.ckpt_path else None
    argv = drop_option(argv, "--ckpt_path")  # the protocol's own; each task's fit starts afresh

    def build_fit(run_name: str, tags: str, exp_name: str) -> tuple[L.Trainer, Any]:
        cli = cli_main([*argv, "--trainer.logger.init_args.run_name", run_name, "--trainer.logger.init_args.tags", tags,
                        "--trainer.logger.init_args.experiment_name", exp_name], run=False)
        # the protocol evaluates (every eval_every epochs, on the kept weights); the config's rollout callback
        # would add its own fit-end evaluation of the final weights to every task
        cli.trainer.callbacks = [c for c in cli.trainer.callbacks if not isinstance(c, RolloutCallback)]
        return cli.trainer, cli.model

    try:
        return run(cfg, probe.datamodule, build_fit, state_dir=state_dir, resume_from=resume)
    except SIGTERMException:  # Lightning's exits 0; a stopped protocol must not read as finished
        raise SystemExit(SIGTERM_STATUS) from None


def arguments(parser: Any) -> None:
    parser.add_argument("--ckpt_path", type=Optional[str], default=None,
                        help="continue a crashed protocol: 'last' (the newest under checkpoint.root_dir/lifelong), "
                             "its parent MLflow run id, or a lifelong_state.pt file")


def resolve_state(value: str, state_dir: Path) -> Path:
    path = Path(value)
    if path.is_file():
        return path
    if value == "last":
        found = sorted(state_dir.glob(f"*/{STATE_FILE}"), key=lambda p: p.stat().st_mtime)
        if not found:
            raise SystemExit(f"error: lifelong --ckpt_path last: no {state_dir}/<run>/{STATE_FILE} (no task has finished yet)")
        return found[-1]
    by_run = state_dir / value / STATE_FILE
    if by_run.is_file():
        return by_run
    raise SystemExit(f"error: lifelong --ckpt_path {value!r}: no such file, not 'last', and no {by_run}")


def drop_option(argv: list[str], name: str) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == name:
            skip = True
        elif not a.startswith(name + "="):
            out.append(a)
    return out
