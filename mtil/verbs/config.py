"""The one config path of every verb: LightningCLI's parser with the project's sections and defaults.

Configs live in ``conf/``. A config may start with ``base: other.yaml`` (relative to itself): the base is
loaded first and this file's keys override it, so ablation configs hold only what they change.
``--ckpt_path`` takes a file, ``last`` (the newest run's last.ckpt under ``checkpoint.root_dir``) or an MLflow run
id; a resumed fit continues in the same MLflow run. The Lightning verbs (fit/validate/test/predict) run through
``cli_main``; the project's own verbs parse with ``verb_config``, the same parser plus their own options, so
``--config``, ``base:``, overrides and ``--print_config`` behave the same everywhere.
"""

from __future__ import annotations

import sys
import warnings
from argparse import ArgumentError
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml
from jsonargparse import Namespace
from lightning.pytorch.cli import LightningCLI

from callbacks.checkpointing import RunCheckpoint
from callbacks.run_metadata import MLflowSaveConfig
from mtil.checkpoints import check_compatible, resolve_ckpt_path, run_id_of
from mtil.lifelong.config import LifelongConfig
from mtil.module import MTILModule

LOGGER_CLASS = "mtil.tracking.MTILMLFlowLogger"
VerbArguments = Callable[[Any], None]  # adds a verb's own options to the parser


class MTILCLI(LightningCLI):
    def __init__(self, *args: Any, verb_arguments: VerbArguments | None = None, instantiate: bool = True, **kwargs: Any) -> None:
        self.verb_arguments, self.instantiate = verb_arguments, instantiate
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser: Any) -> None:
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        # the lifelong protocol's section (python -m mtil lifelong); validated here, unused by the other verbs
        parser.add_class_arguments(LifelongConfig, "lifelong", fail_untyped=False)
        parser.link_arguments("data.obs_spec", "model.obs_spec", apply_on="instantiate")
        parser.link_arguments("data.action_dim", "model.action_dim", apply_on="instantiate")
        parser.link_arguments("data.cached_features", "model.cached_features", apply_on="instantiate")
        if self.verb_arguments is not None:
            self.verb_arguments(parser)

    def instantiate_classes(self) -> None:
        if self.instantiate:
            super().instantiate_classes()

    def _parse_ckpt_path(self) -> None:
        """Resolve ``--ckpt_path`` (file, ``last``, run id) to a file first.

        For validate/test/predict, Lightning then takes the model config from the checkpoint. For fit it does
        not: a resumed fit uses the config given, and a checkpoint that does not fit it is refused with the
        mismatching shapes (``before_fit``) instead of being silently preferred.
        """
        sub = self.config.get("subcommand")
        if not sub or not self.config[sub].get("ckpt_path"):
            return
        cfg = self.config[sub]
        root = cfg.checkpoint.root_dir if cfg.get("checkpoint") else "checkpoints"
        cfg.ckpt_path = str(resolve_ckpt_path(cfg.ckpt_path, root))
        if sub != "fit":
            super()._parse_ckpt_path()

    def before_instantiate_classes(self) -> None:
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        if cfg.trainer.get("strategy") == "ddp":
            # The policy's buffers (normalisation statistics) never change in training, so DDP's broadcast of
            # buffers before every forward is waste, and it would also need every rank to run the same number
            # of validation batches. Users who need it can give a DDPStrategy with broadcast_buffers: true.
            cfg.trainer.strategy = Namespace(class_path="lightning.pytorch.strategies.DDPStrategy",
                                             init_args=Namespace(broadcast_buffers=False))
        if not self.subcommand or not cfg.get("ckpt_path"):
            return
        run_id = run_id_of(cfg.ckpt_path)
        logger = cfg.trainer.get("logger")
        if self.subcommand == "fit" and run_id and logger is not None and not isinstance(logger, (bool, list)):
            if getattr(logger, "class_path", None) in (LOGGER_CLASS, "lightning.pytorch.loggers.MLFlowLogger"):
                logger.init_args.run_id = run_id  # continue the same MLflow run

    def _check_ckpt(self) -> None:
        ckpt = self.config_init[self.subcommand].get("ckpt_path")
        if ckpt:
            check_compatible(ckpt, self.model)

    before_fit = before_validate = before_test = before_predict = _check_ckpt


def trainer_defaults() -> dict[str, Any]:
    return {
        "logger": {"class_path": LOGGER_CLASS},
        "gradient_clip_val": 1.0,
        "log_every_n_steps": 10,
    }


def expand_base_configs(argv: list[str]) -> list[str]:
    """Replace ``--config FILE`` whose YAML has a ``base:`` key by the chain base..., FILE (without the key)."""
    out: list[str] = []
    loaded: set[Path] = set()
    i = 0
    while i < len(argv):
        arg = argv[i]
        value = None
        if arg == "--config" and i + 1 < len(argv):
            value, i = argv[i + 1], i + 2
        elif arg.startswith("--config="):
            value, i = arg.split("=", 1)[1], i + 1
        else:
            out.append(arg)
            i += 1
            continue
        out.extend(_config_chain(Path(value), stack=(), loaded=loaded))
    return out


def _config_chain(path: Path, stack: tuple[Path, ...], loaded: set[Path]) -> list[str]:
    """A base already loaded by an earlier ``--config`` is not loaded again, so that
    ``--config memory_lstm.yaml --config memory_sequence.yaml`` keeps the LSTM (both have base memory.yaml)."""
    if not is_config_file(str(path)):
        return ["--config", str(path)]  # an inline YAML string, or a missing file that LightningCLI reports
    key = path.resolve()
    if key in stack:
        raise SystemExit(f"error: config {path} includes itself through 'base:'")
    if key in loaded:
        return []
    loaded.add(key)
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict) or "base" not in data:
        return ["--config", str(path)]
    base = data.pop("base")
    chain = []
    for b in [base] if isinstance(base, str) else base:
        chain += _config_chain((path.parent / b), stack + (key,), loaded)
    # jsonargparse accepts a YAML string in place of a file name
    return chain + ["--config", yaml.safe_dump(data, sort_keys=False)] if data else chain


def is_config_file(value: str) -> bool:
    """Whether a ``--config`` value names a file (else it is an inline YAML string, or a missing file)."""
    return "\n" not in value and len(value) < 4096 and Path(value).is_file()


def cli_main(args: list[str] | None = None, run: bool = True, verb_arguments: VerbArguments | None = None,
             instantiate: bool = True, parser_kwargs: dict[str, Any] | None = None) -> MTILCLI:
    """Entry point for the Lightning verbs; ``args`` lets tests drive the CLI from Python."""
    argv = expand_base_configs(list(sys.argv[1:] if args is None else args))
    warnings.filterwarnings("ignore", message=".*args parameter is intended to run from within Python.*")
    return MTILCLI(
        MTILModule,
        None,
        subclass_mode_data=True,
        save_config_callback=MLflowSaveConfig,
        save_config_kwargs={"save_to_log_dir": False},
        trainer_defaults=trainer_defaults(),
        seed_everything_default=0,
        args=argv,
        run=run,
        auto_configure_optimizers=False,
        verb_arguments=verb_arguments,
        instantiate=instantiate,
        parser_kwargs=parser_kwargs or {},
    )


def verb_config(verb: str, argv: list[str], verb_arguments: VerbArguments | None = None,
                instantiate: bool = False) -> tuple[MTILCLI, Namespace]:
    """Parse a project verb's arguments with the Lightning verbs' parser (and, with ``instantiate``, build the
    model, data module and trainer as ``fit`` would).

    ``--print_config`` prints the resolved config and exits, as it does for ``fit``; a bad key or value stops
    with jsonargparse's message in one line instead of the whole usage.
    """
    argv = list(argv)
    show = "--print_config" in argv
    if show:
        argv.remove("--print_config")
    try:
        cli = cli_main(argv, run=False, verb_arguments=verb_arguments, instantiate=instantiate and not show,
                       parser_kwargs={"exit_on_error": False, "prog": f"python -m mtil {verb}"})
    except ArgumentError as e:  # jsonargparse's, for a bad key or value (it names them)
        raise SystemExit(f"error: python -m mtil {verb}: {e}") from e
    if show:
        print(cli.parser.dump(cli.config, skip_none=False))
        raise SystemExit(0)
    return cli, cli.config


def namespace_spec(ns: Namespace) -> dict[str, Any]:
    """A ``{class_path, init_args}`` section of a parsed config as plain data."""
    return ns.as_dict() if hasattr(ns, "as_dict") else dict(ns)
