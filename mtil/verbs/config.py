"""The one config path of every verb: LightningCLI's parser with the project's sections and defaults.

Configs live in ``conf/``. A config may start with ``base: other.yaml`` (relative to itself): the base is
loaded first and this file's keys override it, so ablation configs hold only what they change.
``--ckpt_path`` takes a file, ``last`` (the last.ckpt of the most recently started run under
``checkpoint.root_dir``) or an MLflow run id; a resumed fit continues in the same MLflow run. The Lightning verbs (fit/validate/test/predict) run through
``cli_main``; the project's own verbs parse with ``verb_config``, the same parser plus their own options, so
``--config``, ``base:``, overrides and ``--print_config`` behave the same everywhere.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import re
import sys
import warnings
from argparse import ArgumentError
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import yaml
from jsonargparse import Namespace
from lightning.pytorch.cli import LightningCLI
from lightning.pytorch.utilities.exceptions import SIGTERMException

from callbacks.checkpointing import RunCheckpoint
from callbacks.eta import FitETA
from callbacks.memory import PeakMemory
from callbacks.run_metadata import MLflowSaveConfig
from mtil.checkpoints import SAFE_CLASSES, check_compatible, load_checkpoint, resolve_ckpt_path
from mtil.lifelong.config import LifelongConfig
from mtil.module import MTILModule, PolicyModule
from mtil.tracking import CKPT_RUN_KEY, prepare_store, resolve_tracking_uri, run_name_for

LOGGER_CLASS = "mtil.tracking.MTILMLFlowLogger"
SIGTERM_STATUS = 128 + 15  # what a shell reports for a process ended by SIGTERM; a fit stopped by it exits so
VerbArguments = Callable[[Any], None]  # adds a verb's own options to the parser


class MTILCLI(LightningCLI):
    def __init__(self, *args: Any, verb_arguments: VerbArguments | None = None, instantiate: bool = True,
                 run_stem: str = "mtil", **kwargs: Any) -> None:
        self.verb_arguments, self.instantiate, self.run_stem = verb_arguments, instantiate, run_stem
        super().__init__(*args, **kwargs)

    def add_arguments_to_parser(self, parser: Any) -> None:
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        # the lifelong protocol's section (python -m mtil lifelong); validated here, unused by the other verbs
        parser.add_class_arguments(LifelongConfig, "lifelong", fail_untyped=False)
        parser.set_defaults({"model": {"class_path": "mtil.module.MTILModule"}})
        parser.link_arguments("data.obs_spec", "model.init_args.obs_spec", apply_on="instantiate")
        parser.link_arguments("data.action_dim", "model.init_args.action_dim", apply_on="instantiate")
        parser.link_arguments("data.cached_features", "model.init_args.cached_features", apply_on="instantiate")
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
            load_checkpoint(cfg.ckpt_path)  # refused here, with the reason, if it cannot load safely
            with torch.serialization.safe_globals(SAFE_CLASSES):
                super()._parse_ckpt_path()

    def before_instantiate_classes(self) -> None:
        cfg = self.config[self.subcommand] if self.subcommand else self.config
        if cfg.trainer.get("strategy") == "ddp":
            # The policy's buffers (normalisation statistics) never change in training, so DDP's broadcast of
            # buffers before every forward is waste, and it would also need every rank to run the same number
            # of validation batches. Users who need it can give a DDPStrategy with broadcast_buffers: true.
            cfg.trainer.strategy = Namespace(class_path="lightning.pytorch.strategies.DDPStrategy",
                                             init_args=Namespace(broadcast_buffers=False))
        logger = cfg.trainer.get("logger")
        mlflow = logger is not None and not isinstance(logger, (bool, list)) \
            and getattr(logger, "class_path", None) in (LOGGER_CLASS, "lightning.pytorch.loggers.MLFlowLogger")
        if self.subcommand == "fit" and mlflow and cfg.get("ckpt_path"):
            continue_run(cfg.ckpt_path, logger.init_args)
        if self.subcommand == "fit" and mlflow and not logger.init_args.get("run_id") and not logger.init_args.get("run_name"):
            logger.init_args.run_name = run_name_for(self.run_stem)  # what ran and when, not a seeded random name

    def before_fit(self) -> None:
        self._check_ckpt()
        if not any(isinstance(cb, FitETA) for cb in self.trainer.callbacks):
            self.trainer.callbacks.append(FitETA())  # a line with the whole fit's estimated time after 5 steps
        if not any(isinstance(cb, PeakMemory) for cb in self.trainer.callbacks):
            self.trainer.callbacks.append(PeakMemory())  # the fit's peak memory, workers included, in its summary

    def after_fit(self) -> None:
        if self.trainer.is_global_zero:
            from mtil.verbs.summary import fit_summary

            print("\n" + fit_summary(self.trainer), flush=True)

    def _check_ckpt(self) -> None:
        ckpt = self.config_init[self.subcommand].get("ckpt_path")
        if ckpt:
            check_compatible(ckpt, self.model)

    before_validate = before_test = before_predict = _check_ckpt


def continue_run(ckpt_path: str, logger_args: Namespace) -> None:
    """A resumed fit continues the checkpoint's MLflow run when the current store holds it; a checkpoint from
    another store (or without a run) starts a new run here, tagged with where it came from. Says which."""
    ckpt = load_checkpoint(ckpt_path)
    info = dict(ckpt.get(CKPT_RUN_KEY) or {})
    where = f"epoch {ckpt.get('epoch', '?')}, global step {ckpt.get('global_step', '?')}"
    uri = resolve_tracking_uri(logger_args.get("tracking_uri"))
    run_id = info.get("run_id")
    if run_id and run_exists(uri, run_id):
        logger_args.run_id = run_id
        print(f"resuming MLflow run {run_id} from {ckpt_path} ({where})")
        return
    source = f"{info.get('tracking_uri', 'unknown store')}#{run_id}" if run_id else "a checkpoint without an MLflow run"
    logger_args.tags = {**(logger_args.get("tags") or {}), "mtil.resumed_from": source,
                        "mtil.resumed_from_checkpoint": str(Path(ckpt_path).resolve())}
    print(f"resuming from {ckpt_path} ({where}) as a new MLflow run in {uri}: its run {run_id or '-'} is not in this store")


def run_exists(uri: str, run_id: str) -> bool:
    import mlflow

    prepare_store(uri)
    try:
        mlflow.MlflowClient(uri).get_run(run_id)
    except mlflow.exceptions.MlflowException:
        return False
    return True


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
    """Entry point for the Lightning verbs; ``args`` lets tests drive the CLI from Python. A bad key, value or
    file stops with a few lines naming it (and the nearest valid key), not the whole usage."""
    given = list(sys.argv[1:] if args is None else args)
    argv = expand_base_configs(given)
    stem = config_stem(given)
    warnings.filterwarnings("ignore", message=".*args parameter is intended to run from within Python.*")
    if not run or parser_kwargs:
        return _cli(argv, run, verb_arguments, instantiate, parser_kwargs or {}, stem)
    verbs = ("fit", "validate", "test", "predict")
    quiet = {"exit_on_error": False, **{v: {"exit_on_error": False} for v in verbs}}
    try:
        cli = _cli(argv, run, verb_arguments, instantiate, quiet, stem)
    except SIGTERMException:  # Lightning's is a SystemExit with status 0: a stopped fit must not read as finished
        raise SystemExit(SIGTERM_STATUS) from None
    except ArgumentError as e:
        message = str(e)
        if argv and argv[0] in verbs and message.startswith(f"unrecognized arguments: {argv[0]}"):
            # the sub-command parser's own error is lost on the way up: parse its arguments alone to get it
            try:
                _cli(argv[1:], False, verb_arguments, False, {"exit_on_error": False})
            except ArgumentError as inner:
                message = str(inner)
        raise SystemExit(short_error(f"python -m mtil {argv[0] if argv else ''}".strip(), message)) from None
    except ValueError as e:  # a class that refused its arguments while being built (jsonargparse's wrapping)
        if "Does not validate against any of the Union subtypes" not in str(e):
            raise
        raise SystemExit(short_error(f"python -m mtil {argv[0] if argv else ''}".strip(), str(e))) from None
    if getattr(cli, "trainer", None) is not None and cli.trainer.received_sigterm:
        # came after the last training step (the fit-end rollouts, the upload): the fit is whole, but the caller
        # asked to stop, so nothing after it (a benchmark's evaluation) runs
        print(f"SIGTERM received after the fit's last step: the fit finished and its checkpoints are written; "
              f"exiting {SIGTERM_STATUS}", file=sys.stderr, flush=True)
        raise SystemExit(SIGTERM_STATUS)
    return cli


def config_stem(argv: list[str]) -> str:
    """The name of the last config file given (``--config conf/act_lowdim.yaml`` -> ``act_lowdim``), else ``mtil``."""
    stem = "mtil"
    for i, a in enumerate(argv):
        value = a.split("=", 1)[1] if a.startswith("--config=") else (argv[i + 1] if a == "--config" and i + 1 < len(argv) else None)
        if value and is_config_file(value):
            stem = Path(value).stem
    return stem


def short_error(prog: str, message: str) -> str:
    """jsonargparse's message cut to its informative lines, with the nearest valid key for an unknown one."""
    lines = [ln.strip() for ln in message.splitlines() if ln.strip()]
    keep = [ln for ln in lines if not ln.startswith(("Subtypes:", "Given value type:", "Given value:", "- Expected a <class 'NoneType'>", "Errors:"))
            and "Does not validate against any of the Union subtypes" not in ln]
    # nested 'Parser key "model": ... Parser key "lr": <problem>' -> 'model.lr: <problem>' (the key as it is typed)
    nested = [re.fullmatch(r'(?:- )?Parser key "([\w.]+)":', ln) for ln in keep]
    if sum(m is not None for m in nested) >= 2:
        key = ".".join(m.group(1) for m in nested if m)
        rest = [ln for ln, m in zip(keep, nested) if m is None and not ln.startswith("- Problem with given class_path")]
        keep = [f"{key}: {rest[0]}" if rest else key, *rest[1:]]
    hint = nearest_key_hint(message)
    keep = [ln[2:] if ln.startswith("- ") else ln for ln in keep]
    return "\n".join([f"error: {prog}: {keep[0] if keep else message}", *("  " + ln for ln in keep[1:6]), *([hint] if hint else [])])


def class_keys(class_path: str, prefix: str) -> list[str]:
    """Every option of a class as ``prefix.key`` (nested dataclass fields included), for 'did you mean'."""
    from jsonargparse import ArgumentParser

    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
        parser = ArgumentParser(exit_on_error=False)
        parser.add_class_arguments(cls, prefix, fail_untyped=False)
    except Exception:  # noqa: BLE001 - a hint is best effort, never a second error
        return []
    return [a.dest for a in parser._actions if isinstance(a.dest, str) and a.dest.startswith(prefix + ".")]


def nearest_key_hint(message: str) -> str | None:
    """'did you mean ...' for an unknown option, from the parser's keys or the named class's arguments."""
    m = re.search(r"Parser key \"([\w.]+)\":.*?class_path '([\w.]+)'.*?(?:unrecognized arguments: --([\w.]+)|"
                  r"Option '([\w.]+)' is not accepted|Group '([\w.]+)' does not accept option '([\w.]+)')", message, re.S)
    if m:
        prefix, path = m.group(1), m.group(2)
        key = m.group(3) or m.group(4) or f"{m.group(5)}.{m.group(6)}"
        close = difflib.get_close_matches(f"{prefix}.{key}", class_keys(path, prefix), n=1, cutoff=0.6)
        if close:
            return f"  did you mean --{close[0]}?"
    m = re.search(r"Problem with given class_path '([\w.]+)':\s*Option '([\w.]+)' is not accepted", message)
    if m:
        module, _, name = m.group(1).rpartition(".")
        try:
            cls = getattr(importlib.import_module(module), name)
            params = [p for c in cls.__mro__ if "__init__" in vars(c) for p in inspect.signature(c.__init__).parameters
                      if p not in ("self", "args", "kwargs")]
        except (ImportError, AttributeError, TypeError, ValueError):
            return None
        close = difflib.get_close_matches(m.group(2), params, n=1)
        if close:
            return f"  did you mean {close[0]!r} (an argument of {m.group(1)})?"
        return f"  {m.group(1)} takes: {', '.join(dict.fromkeys(params))}" if params else None
    m = re.search(r"unrecognized arguments: --([\w.]+)", message)
    g = re.search(r"(?:Group '([\w.]+)'|Subcommand '\w+') does not accept option '([\w.]+)'", message)
    if m:
        key = m.group(1)
    elif g:
        key = f"{g.group(1)}.{g.group(2)}" if g.group(1) else g.group(2)
    else:
        return None
    try:
        cli = _cli([], False, None, False, {"exit_on_error": False})
    except (ArgumentError, SystemExit):
        return None
    keys = [a.dest for a in cli.parser._actions if isinstance(a.dest, str) and a.dest != "help"]
    close = difflib.get_close_matches(key, keys, n=1, cutoff=0.6)
    return f"  did you mean --{close[0]}?" if close else None


def _cli(argv: list[str], run: bool, verb_arguments: VerbArguments | None, instantiate: bool,
         parser_kwargs: dict[str, Any], run_stem: str = "mtil") -> MTILCLI:
    return MTILCLI(
        PolicyModule,
        None,
        subclass_mode_model=True,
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
        parser_kwargs=parser_kwargs,
        run_stem=run_stem,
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
        raise SystemExit(short_error(f"python -m mtil {verb}", str(e))) from e
    except ValueError as e:  # a section's own validation (e.g. LifelongConfig), naming its key
        raise SystemExit(f"error: python -m mtil {verb}: {e}") from e
    if show:
        print(cli.parser.dump(cli.config, skip_none=False))
        raise SystemExit(0)
    return cli, cli.config


def namespace_spec(ns: Namespace) -> dict[str, Any]:
    """A ``{class_path, init_args}`` section of a parsed config as plain data."""
    return ns.as_dict() if hasattr(ns, "as_dict") else dict(ns)
