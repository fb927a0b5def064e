"""Peak memory of an image config, measured in the two parts that set it, and optionally as a real fit.

    python benchmarks/image_memory.py --config conf/act.yaml --model.encoder.pretrained false \\
        --data.init_args.data_dir /data/act480
    python benchmarks/image_memory.py --config conf/act.yaml ... --fit_steps 1   # also a real fit (slow on a CPU)

A fit of whole image trajectories holds, at its peak, what the data loader has in flight (the batch being
trained on, the batches the workers prepare ahead, each worker's episodes while it pads them) and, in the main
process, the activations of one chunk of ``encoder.frame_chunk`` frames while its backward runs (with
activation checkpointing the other chunks keep only their features). On a CPU one training step of
``conf/act.yaml`` (8 x 400 frames at 480x640 through ResNet-18) takes about an hour, so this script measures the
two parts apart, each with the sampler every fit uses (``callbacks.memory.PeakMemory``: anonymous memory of the
process and its workers, plus the shared memory the batches travel in):

1. the data side: the config's own training loader, with its default workers, iterated for ``--batches``
   batches, each held ``--hold_s`` seconds as a training step would hold it;
2. one chunk: ``frame_chunk`` frames at the configured resolution through the config's image encoder, forward
   and backward, in training mode (the peak above the process's memory before it).

Their sum is the fit's expected peak (the model's own weights and optimizer state are printed beside it).
``--fit_steps K`` also runs the config's real fit for K steps and reports its measured peak, to check the sum.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

GB = 1e9


def gb(x: float) -> str:
    return f"{x / GB:.2f} GB"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batches", type=int, default=6, help="training batches the data side is measured over")
    p.add_argument("--hold_s", type=float, default=3.0, help="seconds each batch is held, as a training step would")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--fit_steps", type=int, default=0, help="also run the real fit for this many steps")
    args, overrides = p.parse_known_args()
    import psutil
    import torch

    from callbacks.memory import PeakMemory, tree_memory
    from mtil.cli import cli_main

    if args.threads:
        torch.set_num_threads(args.threads)
    cli = cli_main([*overrides, "--trainer.logger", "false"], run=False)
    dm, module = cli.datamodule, cli.model
    if not dm.data_ready():
        raise SystemExit(f"image_memory: the config's data is missing ({dm.describe_source()}); generate it first")
    dm.prepare_data()
    dm.setup("fit")
    spec = module.policy.obs_spec
    cams = [k for k, s in spec.items() if len(s) == 3]
    if not cams:
        raise SystemExit("image_memory: the config has no camera")
    enc_cfg = module.policy.encoder.images[cams[0]].cfg
    loader = dm.train_dataloader()
    workers, ahead = loader.num_workers, (loader.prefetch_factor if loader.num_workers else 0)
    params = sum(p.numel() * p.element_size() for p in module.parameters())
    print(f"config: {' '.join(overrides)}\n{platform.node()}, {psutil.cpu_count()} CPUs, "
          f"{psutil.virtual_memory().total / GB:.0f} GB; torch {torch.__version__}, {torch.get_num_threads()} threads",
          flush=True)

    # 2 first (one process, nothing in flight yet): one chunk's activations, forward + backward
    enc = module.policy.encoder.images[cams[0]]
    enc.train()
    c, h, w = spec[cams[0]]
    frames = torch.randint(0, 256, (enc_cfg.frame_chunk, c, h, w), dtype=torch.uint8)
    meter = PeakMemory(interval_s=0.05)
    before, _ = tree_memory(psutil.Process())
    meter.start()
    t0 = time.perf_counter()
    enc(frames).float().sum().backward()
    chunk_s = time.perf_counter() - t0
    meter.stop()
    chunk = meter.peak_bytes - before
    module.zero_grad(set_to_none=True)
    del frames

    # 1: the data side, the config's own loaders and workers: two validation batches first (Lightning's sanity
    # check; the validation workers persist beside the training ones), then the training batches
    meter = PeakMemory(interval_s=0.2)
    base, _ = tree_memory(psutil.Process())
    meter.start()
    t0 = time.perf_counter()
    val_loader = dm.val_dataloader()
    for _, _batch in zip(range(2), val_loader):
        pass
    del _batch
    batch_bytes, n = 0, 0
    it = iter(loader)
    for n in range(1, args.batches + 1):
        try:
            batch = next(it)
        except StopIteration:
            n -= 1
            break
        batch_bytes = max(batch_bytes, sum(v.numel() * v.element_size() for v in batch["obs"].values()))
        time.sleep(args.hold_s)
        del batch
    data_s = time.perf_counter() - t0
    meter.stop()
    del it
    data = meter.peak_bytes

    print(f"\n| part | measured | what |\n|---|---:|---|")
    print(f"| data side | {gb(data)} | 2 validation batches, then {n} training batches, with {workers} worker(s) per "
          f"loader, {ahead} batch(es) ahead each; "
          f"largest batch's observations {gb(batch_bytes)}; each held {args.hold_s:g} s ({data_s:.0f} s in all); "
          f"the process alone before: {gb(base)} |")
    print(f"| one chunk, forward + backward | {gb(chunk)} | {enc_cfg.frame_chunk} frames of {h}x{w} through "
          f"{enc_cfg.image_backbone} ({'checkpointed' if enc_cfg.checkpointing else 'no checkpointing'}), {chunk_s:.0f} s |")
    print(f"| model weights (+ grads and Adam state: x4) | {gb(params)} ({gb(4 * params)}) | {len(cams)} camera(s) |")
    print(f"| **expected fit peak** | **{gb(data + chunk + 3 * params)}** | data side + one chunk + grads and Adam state |")

    if args.fit_steps:  # in a fresh process: nothing of the measurements above is still alive
        del loader, val_loader
        with tempfile.TemporaryDirectory() as ckpt:
            argv = [sys.executable, "-m", "mtil", "fit", *overrides, "--trainer.logger", "false", "--trainer.max_steps",
                    str(args.fit_steps), "--trainer.enable_progress_bar", "false", "--trainer.callbacks.episodes", "1",
                    "--trainer.callbacks.max_steps", "1", "--checkpoint.root_dir", ckpt]
            env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
            out = subprocess.run(argv, capture_output=True, text=True, env=env)
        line = next((x for x in out.stdout.splitlines() if x.startswith("memory     peak")), None)
        if out.returncode or line is None:
            raise SystemExit(f"image_memory: the fit failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
        print(f"| real fit, {args.fit_steps} step(s) | {line.split()[2]} GB | the fit's own closing line: {line[11:]} |")


if __name__ == "__main__":
    main()
