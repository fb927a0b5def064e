"""``python -m mtil lifelong``: LIBERO's lifelong protocol (``mtil.lifelong.protocol``) from a config.

    python -m mtil lifelong --config conf/libero_long.yaml [--lifelong.strategy sequential] [--trainer.max_epochs 50]

The config is a ``fit`` config whose data module serves a task sequence (``LiberoDataModule``,
``MultiTaskDataModule``) plus a ``lifelong:`` section (``LifelongConfig``; ``--lifelong.KEY VALUE`` overrides
it). It is parsed by the same parser as ``fit``; every task's trainer and module are built from it.
"""

from __future__ import annotations

import sys
from typing import Any

import lightning as L

from mtil.lifelong.config import LifelongConfig
from mtil.lifelong.protocol import run
from mtil.verbs.config import cli_main, expand_base_configs, verb_config


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return {}
    argv = expand_base_configs(argv)
    if "--print_config" in argv:  # the config as every task's fit gets it (the probe below has no logger)
        verb_config("lifelong", argv)
    # the data module that serves the task sequence, built once; a bad key or value stops here in one line
    probe, parsed = verb_config("lifelong", [*argv, "--trainer.logger", "false"], instantiate=True)
    cfg = LifelongConfig(**vars(parsed.lifelong))

    def build_fit(run_name: str, tags: str, exp_name: str) -> tuple[L.Trainer, Any]:
        cli = cli_main([*argv, "--trainer.logger.init_args.run_name", run_name, "--trainer.logger.init_args.tags", tags,
                        "--trainer.logger.init_args.experiment_name", exp_name], run=False)
        return cli.trainer, cli.model

    return run(cfg, probe.datamodule, build_fit)
