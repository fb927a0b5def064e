"""How well can a from-scratch image encoder find ACT's cube? A supervised probe behind conf/act_cpu.yaml.

Imitating the transfer-cube demonstrations from the top camera needs the cube's (x, y) from the frame to about a
centimetre (the grasp's tolerance). This script trains the small CNN + spatial softmax of ``mtil.nn.encoders``
(with a linear head) to regress the cube's (x, y) from reset frames of ``AlohaEnv``, for each way of framing the
camera, and prints the held-out error. Same steps, batch, optimiser and seed for every variant.

``--checkpoint CKPT --data_dir DIR`` instead probes a trained policy: its image encoder's spatial-softmax keypoints
on the first frame of each episode in DIR (as evaluation crops them) against the cube's (x, y) stored in
``env_state``: the best single keypoint's correlation and the leave-one-out error of a ridge regression.

    python benchmarks/cube_localisation.py --steps 400
    python benchmarks/cube_localisation.py --checkpoint checkpoints/.../last.ckpt --data_dir data/act/sim_transfer_cube_roi96x128
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch import nn

from mtil.envs.aloha import AlohaEnv
from mtil.nn.encoders import EncoderConfig, ImageEncoder

# (name, render height, render width, region of interest [top, left, height, width] or None, random crop or None)
VARIANTS = [
    ("96x128 full frame, random crop 88x120", 96, 128, None, [88, 120]),
    ("96x128 full frame, no crop", 96, 128, None, None),
    ("96x128 table region of a 240x320 render, random crop 88x120", 240, 320, [92, 116, 96, 128], [88, 120]),
    ("96x128 table region of a 240x320 render, no crop", 240, 320, [92, 116, 96, 128], None),
]


def frames_and_targets(height: int, width: int, roi, n: int, seed0: int) -> tuple[torch.Tensor, torch.Tensor]:
    env = AlohaEnv("sim_transfer_cube", cameras=("top",), height=height, width=width, fast_render=True, roi=roi)
    frames, xy = [], []
    for s in range(seed0, seed0 + n):
        obs, _ = env.reset(seed=s)
        frames.append(obs["top"])
        xy.append(obs["env_state"][:2])
    return torch.from_numpy(np.stack(frames)), torch.from_numpy(np.stack(xy)).float()


def probe(train, test, crop, steps: int, batch: int, seed: int) -> float:
    torch.manual_seed(seed)
    enc = ImageEncoder(EncoderConfig(image_backbone="small_cnn", pool="spatial_softmax", crop=crop, image_features=64))
    head = nn.Sequential(nn.ReLU(), nn.Linear(64, 2))
    (xtr, ytr), (xte, yte) = train, test
    mu, sd = ytr.mean(0), ytr.std(0)
    opt = torch.optim.Adam([*enc.parameters(), *head.parameters()], lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    enc.train()
    for _ in range(steps):
        idx = torch.randint(0, len(xtr), (batch,), generator=gen)
        loss = ((head(enc(xtr[idx])) - (ytr[idx] - mu) / sd) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    enc.eval()
    with torch.no_grad():
        pred = head(enc(xte)) * sd + mu
    return float((pred - yte).norm(dim=-1).mean()) * 100  # cm


def probe_checkpoint(checkpoint: str, data_dir: str, camera: str = "top", ridge: float = 0.01) -> None:
    import h5py

    from datamodules.episodes import list_episodes
    from mtil.models import load_policy

    enc = load_policy(checkpoint).eval().encoder.images[camera]
    keypoints, xy = [], []
    for path in list_episodes(data_dir):
        with h5py.File(path, "r") as f:
            frame = torch.from_numpy(f[f"observations/images/{camera}"][0:1]).permute(0, 3, 1, 2)
            xy.append(f["observations/env_state"][0, :2])
        keypoints.append(enc.backbone_features(frame)[0])  # the spatial softmax's (x, y) pairs, evaluation's crop
    k, y = torch.stack(keypoints).double().numpy(), np.stack(xy).astype(np.float64)
    best = [max(abs(np.corrcoef(k[:, j], y[:, d])[0, 1]) for j in range(k.shape[1])) for d in range(2)]
    z = np.c_[(k - k.mean(0)) / (k.std(0) + 1e-9), np.ones(len(k))]
    errs = []
    for i in range(len(z)):  # leave one episode out
        keep = np.arange(len(z)) != i
        w = np.linalg.solve(z[keep].T @ z[keep] + ridge * np.eye(z.shape[1]), z[keep].T @ y[keep])
        errs.append(np.linalg.norm(z[i] @ w - y[i]))
    print(f"{checkpoint}: {len(k)} episodes' first frames, {k.shape[1] // 2} keypoints")
    print(f"best single keypoint |corr| with cube x, y: {best[0]:.3f}, {best[1]:.3f}; ridge ({ridge}) leave-one-out "
          f"error {100 * np.mean(errs):.2f} cm (predicting the mean: {100 * np.linalg.norm(y - y.mean(0), axis=1).mean():.2f} cm)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--train", type=int, default=400, help="reset frames to train on (seeds 0..)")
    ap.add_argument("--test", type=int, default=100, help="held-out reset frames (seeds 100000..)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--checkpoint", help="probe this trained policy's keypoints instead (with --data_dir)")
    ap.add_argument("--data_dir", help="ACT episodes with env_state, for --checkpoint")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.checkpoint:
        if not args.data_dir:
            ap.error("--checkpoint needs --data_dir")
        probe_checkpoint(args.checkpoint, args.data_dir)
        return
    print(f"cube (x, y) from one reset frame: small CNN + spatial softmax from scratch, {args.steps} steps of "
          f"{args.batch}, Adam 1e-3; {args.train} train / {args.test} held-out frames; torch threads {torch.get_num_threads()}")
    print("| framing | held-out error (cm), per seed | mean | seconds |")
    print("|---|---|---:|---:|")
    for name, h, w, roi, crop in VARIANTS:
        train = frames_and_targets(h, w, roi, args.train, 0)
        test = frames_and_targets(h, w, roi, args.test, 100_000)
        t0 = time.perf_counter()
        errs = [probe(train, test, crop, args.steps, args.batch, s) for s in args.seeds]
        print(f"| {name} | {' / '.join(f'{e:.2f}' for e in errs)} | {np.mean(errs):.2f} | "
              f"{time.perf_counter() - t0:.0f} |", flush=True)
    spread = train[1].std(0) * 100
    print(f"(predicting the mean: about {float(spread.norm()):.1f} cm; the cube is 4 cm wide)")


if __name__ == "__main__":
    main()
