"""Datasets written by ``export-lerobot``, read by LeRobot's own loader: every row and frame compared.

LeRobot pins an older torch than this project, so it lives in its own environment, e.g.

    python -m venv --system-site-packages /work/lrvenv
    /work/lrvenv/bin/pip install --no-deps lerobot==0.4.4
    /work/lrvenv/bin/pip install "datasets>=4,<5" draccus==0.10.0 jsonlines deepdiff einops "av>=15,<16" accelerate \
        "torch==2.10.*" "torchvision==0.25.*"
    python benchmarks/lerobot_compat.py --lerobot-python /work/lrvenv/bin/python DATASET [DATASET ...]

With ``--make-with-lerobot DIR`` it first records a small dataset with LeRobot's own writer
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode``: a video camera, an image camera stored in the
parquet rows, two tasks) and compares that one too: the reading direction, on a dataset this project did not
write. For each dataset folder this script (in the project's environment) reads every episode with
``LeRobotDataModule``, runs a child in LeRobot's environment that loads the folder with
``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=DIR)`` (a v2.1 folder is converted first with
LeRobot's ``convert_dataset_v21_to_v30``, as LeRobot 0.4 reads only v3.0) and reads every frame, and prints the
largest difference per feature (0 means LeRobot and this project see the same numbers and pixels).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = r"""
import json, shutil, sys
from pathlib import Path
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root, out, tmp = sys.argv[1], sys.argv[2], Path(sys.argv[3])
version = json.loads((Path(root) / "meta" / "info.json").read_text())["codebase_version"]
if version != "v3.0":  # LeRobot 0.4 reads v3.0 only: a v2.x copy goes through its own converter first
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import convert_dataset
    shutil.copytree(root, tmp / "local" / "check")
    convert_dataset("local/check", root=tmp, push_to_hub=False)
    root = str(tmp / "local" / "check")
ds = LeRobotDataset("local/check", root=root, video_backend="pyav")
keys = [k for k, f in ds.meta.features.items() if f["dtype"] in ("float32", "video", "image") and k != "timestamp"]
arrays = {k: [] for k in keys}
episode = []
for i in range(len(ds)):
    item = ds[i]
    episode.append(int(item["episode_index"]))
    for k in keys:
        v = item[k].numpy()
        arrays[k].append((v * 255).round().astype(np.uint8) if ds.meta.features[k]["dtype"] != "float32" else v)
np.savez(out, episode=np.array(episode), **{k: np.stack(v) for k, v in arrays.items()})
print(json.dumps({"version": version + ("" if version == "v3.0" else "->v3.0"), "episodes": ds.num_episodes, "frames": ds.num_frames,
                  "tasks": list(ds.meta.tasks.index)}))
"""


MAKE = r"""
import sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
features = {
    "observation.state": {"dtype": "float32", "shape": (6,), "names": [f"joint{i}" for i in range(6)]},
    "action": {"dtype": "float32", "shape": (6,), "names": [f"joint{i}" for i in range(6)]},
    "observation.images.cam": {"dtype": "video", "shape": (64, 80, 3), "names": ["height", "width", "channels"]},
    "observation.images.wrist": {"dtype": "image", "shape": (32, 32, 3), "names": ["height", "width", "channels"]},
}
ds = LeRobotDataset.create("local/made", fps=30, features=features, root=root, use_videos=True)
rng = np.random.default_rng(0)
yy, xx = np.mgrid[0:64, 0:80]
for ep in range(5):
    for t in range(20 + 5 * ep):
        cam = np.stack([(xx * 3 + t) % 256, (yy * 4 + 10 * ep) % 256, np.full_like(xx, 7 * t % 256)], -1).astype(np.uint8)
        ds.add_frame({"observation.state": rng.normal(size=6).astype(np.float32),
                      "action": rng.normal(size=6).astype(np.float32), "observation.images.cam": cam,
                      "observation.images.wrist": rng.integers(0, 255, (32, 32, 3), dtype=np.uint8),
                      "task": "pick" if ep % 2 else "place"})
    ds.save_episode()
ds.finalize()
"""


def ours(root: str) -> dict[str, np.ndarray]:
    """Every frame of every episode as this project reads it, in LeRobot's keys and layouts (images (3, H, W))."""
    from datamodules.lerobot import LeRobotDataModule

    dm = LeRobotDataModule(root, val_fraction=0.0, task_embedding="none")
    dm.setup("fit")
    ds = dm.make_dataset(dm.trajectory_ids(), False)
    out: dict[str, list[np.ndarray]] = {"action": []}
    for i in range(len(ds)):
        item = ds[i]
        out["action"].append(item["action"].numpy())
        groups: dict[str, list[np.ndarray]] = {}
        for name, (key, _, _) in dm.vectors.items():
            groups.setdefault(key, []).append(item["obs"][name].numpy())
        for key, parts in groups.items():
            out.setdefault(key, []).append(np.concatenate(parts, 1))
        for name, key in dm.camera_map.items():
            out.setdefault(key, []).append(item["obs"][name].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("datasets", nargs="*")
    p.add_argument("--lerobot-python", required=True, help="an interpreter with lerobot installed")
    p.add_argument("--make-with-lerobot", metavar="DIR", default=None,
                   help="first write a small dataset with LeRobot's own recorder (a video camera, an image camera, "
                        "two tasks) into DIR and compare it too")
    args = p.parse_args()
    if args.make_with_lerobot:
        run = subprocess.run([args.lerobot_python, "-c", MAKE, args.make_with_lerobot], capture_output=True, text=True)
        if run.returncode != 0:
            print(f"LeRobot's recorder failed:\n{run.stderr[-2000:]}")
            sys.exit(1)
        args.datasets.append(args.make_with_lerobot)
    print(f"{'dataset':<40} {'version':<12} {'frames':>7}  feature                        max |LeRobot - ours|")
    for root in args.datasets:
        with tempfile.TemporaryDirectory() as tmp:
            npz = Path(tmp) / "lerobot.npz"
            run = subprocess.run([args.lerobot_python, "-c", CHILD, root, str(npz), tmp], capture_output=True, text=True)
            if run.returncode != 0:
                print(f"{root}: LeRobot's loader failed:\n{run.stderr[-2000:]}")
                sys.exit(1)
            meta = json.loads(run.stdout.strip().splitlines()[-1])
            theirs = dict(np.load(npz))
        mine = ours(root)
        for key in sorted(k for k in theirs if k != "episode"):
            if key not in mine:
                continue
            a, b = theirs[key].astype(np.float64), mine[key].astype(np.float64)
            diff = "shape " + str(a.shape) + " vs " + str(b.shape) if a.shape != b.shape else f"{np.abs(a - b).max():g}"
            print(f"{Path(root).name:<40} {meta['version']:<12} {meta['frames']:>7}  {key:<30} {diff}")


if __name__ == "__main__":
    main()
