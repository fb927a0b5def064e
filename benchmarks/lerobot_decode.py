"""LeRobot video datasets on this CPU: decoding throughput per codec and decoder, and training throughput from
video against the same episodes from HDF5.

    python benchmarks/lerobot_decode.py [--episodes 4] [--size 480 640] [--train-size 120 160] [--epochs 4]
        [--workdir /tmp/lerobot_bench] [--threads 1]

1. ACT's transfer-cube demonstrations with the top camera at ``--size`` (ALOHA's 480x640), generated as HDF5
   (gzip, the project's default), exported with ``export_lerobot`` as LeRobot v3.0 with AV1 (LeRobot's default
   codec, key frame every 2 frames) and with H.264.
2. Decoding: every episode decoded whole, frames per second, through PyAV as ``LeRobotDataModule`` reads it
   (one pass per episode, RGB conversion included) and, when it is importable, torchcodec (LeRobot's default
   decoder); against reading the same frames from the HDF5 files; and the codec's loss against them (mean
   absolute error, PSNR).
3. Training: the same small image policy (small CNN, frames resized to ``--train-size``) fitted for ``--epochs``
   epochs from the HDF5 files, from the AV1 dataset decoding every epoch, and from the AV1 dataset with the
   decoded-frame cache; median seconds per training epoch after the first.

Prints Markdown tables (and ``--out`` JSON).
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

import numpy as np
import torch

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO)]


def decoders() -> dict[str, object]:
    """name -> (path, start, times, fps) -> frames, for the decoders importable here."""
    from datamodules.lerobot import decode_episode

    out: dict[str, object] = {"PyAV": lambda p, s, t, f: decode_episode(p, s, t, f, "bench")}
    try:
        from torchcodec.decoders import VideoDecoder

        def torchcodec(path, start, times, fps):
            dec = VideoDecoder(str(path), device="cpu", seek_mode="approximate")
            return dec.get_frames_played_in_range(start, start + len(times) / fps).data

        out["torchcodec"] = torchcodec
    except ImportError as e:
        print(f"torchcodec not measured: {e}")
    return out


def decode_rates(root: Path, threads: int) -> dict[str, float]:
    from datamodules.lerobot import LeRobotFolder

    folder = LeRobotFolder(root)
    key = folder.camera_keys[0]
    rates = {}
    for name, fn in decoders().items():
        frames, t0 = 0, time.perf_counter()
        try:
            for e in folder.episodes:
                rel, start, _ = e["videos"][key]
                out = fn(folder.root / rel, start, np.arange(e["length"]) / folder.fps, folder.fps)
                assert len(out) == e["length"], (name, len(out), e["length"])
                frames += len(out)
        except (OSError, RuntimeError) as err:  # torchcodec without the FFmpeg libraries it loads
            print(f"{name} not measured: {type(err).__name__}: {str(err).splitlines()[0][:160]}")
            continue
        rates[name] = frames / (time.perf_counter() - t0)
    return rates


def hdf5_rate(data_dir: Path) -> float:
    from datamodules.episodes import EpisodeDataset, list_episodes

    files = list_episodes(data_dir)
    ds = EpisodeDataset(files, [], ["top"], 14)
    frames, t0 = 0, time.perf_counter()
    for i in range(len(ds)):
        frames += len(ds.frames(i, "top"))
    return frames / (time.perf_counter() - t0)


def fidelity(hdf5_dir: Path, root: Path) -> dict[str, float]:
    """Decoded frames against the HDF5 originals: mean absolute error (grey levels of 255) and PSNR (dB)."""
    from datamodules.episodes import EpisodeDataset, list_episodes
    from datamodules.lerobot import LeRobotDataModule

    original = EpisodeDataset(list_episodes(hdf5_dir), [], ["top"], 14)
    dm = LeRobotDataModule(str(root), obs_keys=["observation.images.top"], val_fraction=0.0, task_embedding="none")
    ds = dm.make_dataset(dm.trajectory_ids(), False)
    abs_sum = sq_sum = n = 0.0
    for i in range(len(ds)):
        a, b = original.frames(i, "top"), ds.frames(i, "top")
        for t in range(0, len(a), 50):  # 50 frames at a time: a 480x640 episode in floats is gigabytes
            d = a[t : t + 50].float() - b[t : t + 50].float()
            abs_sum += d.abs().sum(dtype=torch.float64).item()
            sq_sum += d.square().sum(dtype=torch.float64).item()
            n += d.numel()
    mse = sq_sum / n
    return {"mean_abs": abs_sum / n, "psnr": float(10 * np.log10(255**2 / mse)) if mse > 0 else float("inf")}


def epoch_timer():
    """A Lightning callback keeping the seconds of each training epoch (loading, forward, backward, optimiser)."""
    import lightning as L

    class EpochTimes(L.Callback):
        def __init__(self) -> None:
            self.seconds: list[float] = []

        def on_train_epoch_start(self, trainer, module) -> None:
            self._t = time.perf_counter()

        def on_train_epoch_end(self, trainer, module) -> None:
            self.seconds.append(time.perf_counter() - self._t)

    return EpochTimes()


def train_epochs(data: list[str], train_size: list[int], epochs: int, workdir: Path, name: str) -> list[float]:
    from mtil.verbs.config import cli_main

    args = ["--config", str(REPO / "conf" / "act.yaml"), *data,
            "--trainer.max_epochs", str(epochs), "--trainer.check_val_every_n_epoch", str(epochs + 1),
            "--trainer.callbacks", "[]", "--trainer.logger", "false", "--trainer.enable_progress_bar", "false",
            "--trainer.enable_model_summary", "false",
            "--checkpoint.root_dir", str(workdir / "ckpt" / name),
            "--data.init_args.image_size", json.dumps(train_size), "--data.init_args.batch_size", "2",
            "--data.init_args.num_workers", "0",
            "--model.chunk_size", "20", "--model.backbone.d_model", "64", "--model.backbone.n_layers", "2",
            "--model.backbone.d_state", "16", "--model.backbone.headdim", "16",
            "--model.encoder.image_backbone", "small_cnn", "--model.encoder.pretrained", "false",
            "--model.encoder.image_features", "64", "--model.encoder.checkpointing", "false"]
    cli = cli_main(args, run=False)
    timer = epoch_timer()
    cli.trainer.callbacks.append(timer)
    cli.trainer.fit(cli.model, datamodule=cli.datamodule)
    return timer.seconds


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--size", type=int, nargs=2, default=[480, 640])
    p.add_argument("--train-size", type=int, nargs=2, default=[120, 160])
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--workdir", default="/tmp/lerobot_bench")
    p.add_argument("--out", default=None)
    p.add_argument("--skip-train", action="store_true", help="decoding only")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from datamodules.act import ACTDataModule
    from datamodules.lerobot import export_lerobot

    work = Path(args.workdir)
    h, w = args.size
    kw = dict(data_dir=str(work / f"hdf5_{h}x{w}"), num_episodes=args.episodes, gen_height=h, gen_width=w, val_fraction=0.0)
    dm = ACTDataModule(**kw)
    dm.prepare_data()
    sets = {}
    for codec in ("av1", "h264"):
        root = work / f"lerobot_{h}x{w}_{codec}"
        if not (root / "meta" / "info.json").is_file():
            t0 = time.perf_counter()
            export_lerobot(ACTDataModule(**kw), root, vcodec=codec, source={"class_path": "datamodules.act.ACTDataModule", "init_args": kw})
            print(f"exported {root.name} in {time.perf_counter() - t0:.0f} s")
        sets[codec] = root
    size = lambda d: sum(f.stat().st_size for f in Path(d).rglob("*") if f.is_file()) / 1e6  # noqa: E731
    rows = {"hdf5 (gzip)": {"read": hdf5_rate(Path(kw["data_dir"])), "MB": size(kw["data_dir"]), "mean_abs": 0.0,
                            "psnr": float("inf")}}
    for codec, root in sets.items():
        loss = fidelity(Path(kw["data_dir"]), root)
        for dec, rate in decode_rates(root, args.threads).items():
            rows[f"{codec} / {dec}"] = {"read": rate, "MB": size(root / "videos"), **loss}
    print(f"\nDecoding {args.episodes} episodes x 400 frames at {h}x{w}, {args.threads} thread(s) for torch; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores\n")
    print("| source / decoder | frames/s | MB on disk | mean abs error (of 255) | PSNR dB |\n|---|---:|---:|---:|---:|")
    for name, r in rows.items():
        print(f"| {name} | {r['read']:.0f} | {r['MB']:.1f} | {r['mean_abs']:.2f} | {r['psnr']:.1f} |")
    if args.skip_train:
        return

    train = {}
    th, tw = args.train_size
    hdf5 = ["--data.init_args.data_dir", kw["data_dir"], "--data.init_args.num_episodes", str(args.episodes),
            "--data.init_args.gen_height", str(h), "--data.init_args.gen_width", str(w), "--data.init_args.val_fraction", "0.0"]
    lerobot = ["--data", "datamodules.lerobot.LeRobotDataModule", "--data.init_args.root", str(sets["av1"]),
               "--data.init_args.obs_keys", '["observation.state", "observation.images.top"]', "--data.init_args.val_fraction", "0.0"]
    cache = work / f"frame_cache_{th}x{tw}"
    for name, data in (("HDF5 (gzip)", hdf5), ("LeRobot AV1, decoded every epoch", lerobot),
                       ("LeRobot AV1, decoded-frame cache", [*lerobot, "--data.init_args.frame_cache", str(cache)])):
        secs = train_epochs(data, args.train_size, args.epochs, work, name.split()[0] + str(len(train)))
        train[name] = {"epochs": secs, "median_after_first": statistics.median(secs[1:]) if len(secs) > 1 else secs[0]}
    base = train["HDF5 (gzip)"]["median_after_first"]
    print(f"\nTraining {args.epochs} epochs, {args.episodes} episodes, frames resized to {th}x{tw}, small CNN, batch 2\n")
    print("| data | s/epoch (median after the first) | first epoch s | vs HDF5 |\n|---|---:|---:|---:|")
    for name, r in train.items():
        print(f"| {name} | {r['median_after_first']:.1f} | {r['epochs'][0]:.1f} | {r['median_after_first'] / base:.2f}x |")
    if args.out:
        Path(args.out).write_text(json.dumps({"decode": rows, "train": train, "args": vars(args)}, indent=1))


if __name__ == "__main__":
    main()
