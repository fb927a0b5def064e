"""``python -m mtil VERB``: dispatches to the verbs; the config path they share is ``mtil.verbs.config``."""

from __future__ import annotations

import importlib
import sys

from mtil.allocator import configure_allocator
from mtil.verbs.config import cli_main

LIGHTNING_VERBS = ("fit", "validate", "test", "predict")

# verb -> (module with main(argv), one line of help); imported on use, so `fit` does not pay for the others
VERBS = {
    "fit": ("", "train a policy (LightningCLI): python -m mtil fit --config conf/memory.yaml"),
    "validate": ("", "validation loss of a checkpoint (LightningCLI)"),
    "test": ("", "test loss of a checkpoint (LightningCLI)"),
    "predict": ("", "predict action chunks with a checkpoint (LightningCLI)"),
    "evaluate": ("mtil.verbs.evaluate", "closed-loop rollouts of a checkpoint: python -m mtil evaluate --ckpt_path PATH --episodes 50"),
    "generate": ("mtil.verbs.generate", "scripted demonstrations: python -m mtil generate {act,robomimic} --task TASK --episodes N --out PATH"),
    "lifelong": ("mtil.verbs.lifelong", "LIBERO's lifelong protocol (EWC / sequential; FWT, NBT, AUC): python -m mtil lifelong --config conf/libero_long.yaml"),
    "runs": ("mtil.verbs.runs", "the fits under a checkpoint root (status, epochs, best val/loss): python -m mtil runs"),
    "export-shards": ("mtil.verbs.export_shards", "a config's trajectories as WebDataset shards: python -m mtil export-shards --config C --out DIR"),
    "export-lerobot": ("mtil.verbs.export_lerobot", "a config's trajectories as a LeRobot dataset: python -m mtil export-lerobot --config C --out DIR"),
}


def usage() -> str:
    lines = ["usage: python -m mtil VERB [options]   (python -m mtil VERB --help for a verb's options)", "", "verbs:"]
    lines += [f"  {name:<14} {desc}" for name, (_, desc) in VERBS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    verb = argv[0]
    note = configure_allocator()  # MTIL_MALLOC, before the verb allocates anything large
    if note:
        print(note, flush=True)
    if verb in LIGHTNING_VERBS:
        cli_main(argv)
        return
    if verb in VERBS:
        importlib.import_module(VERBS[verb][0]).main(argv[1:])
        return
    raise SystemExit(f"error: unknown verb {verb!r}\n\n{usage()}")
