"""``python -m mtil export-lerobot``: a config's training and validation trajectories as a LeRobot dataset.

    python -m mtil export-lerobot --config conf/memory.yaml --out data/lerobot/memory_cue [--version v3.0|v2.1]
        [--vcodec av1|h264] [--fps N] [--gop 2] [--crf 30] [--data.init_args.KEY VALUE ...]

The config is parsed as ``fit`` parses it; only its ``data`` section is used. The folder is LeRobot's layout
(``datamodules.lerobot``): load it with ``lerobot.datasets.lerobot_dataset.LeRobotDataset(repo_id, root=DIR)``,
push it with ``hf upload --repo-type dataset``, or train on it here with ``conf/lerobot.yaml``. Its
``meta/mtil.json`` records the data module, so ``fit``'s rollouts and ``evaluate`` rebuild the environment.
"""

from __future__ import annotations

import json
from typing import Any

from datamodules.base import instantiate
from datamodules.lerobot import CODECS, export_lerobot
from mtil.verbs.config import namespace_spec, verb_config


def arguments(parser: Any) -> None:
    parser.add_argument("--out", type=str, default=None, help="directory to create (must not exist or be empty)")
    parser.add_argument("--version", type=str, default="v3.0", choices=["v3.0", "v2.1"], help="LeRobot format version")
    parser.add_argument("--vcodec", type=str, default="av1", choices=sorted(CODECS), help="video codec of the cameras")
    parser.add_argument("--fps", type=float, default=None, help="frames per second (default: the environment's rate)")
    parser.add_argument("--gop", type=int, default=2, help="frames between key frames (LeRobot's default 2: fast seeks)")
    parser.add_argument("--crf", type=int, default=30, help="video quality (lower: better, larger)")
    parser.add_argument("--robot-type", "--robot_type", dest="robot_type", type=str, default=None, help="info.json robot_type")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    _, cfg = verb_config("export-lerobot", list(argv or []), arguments)
    if not cfg.get("out"):
        raise SystemExit("error: python -m mtil export-lerobot: --out DIR is required")
    source = json.loads(json.dumps(namespace_spec(cfg.data), default=str))
    dm = instantiate(source, "data")
    info = export_lerobot(dm, cfg.out, cfg.version, cfg.fps, cfg.vcodec, cfg.gop, cfg.crf, source=source,
                          robot_type=cfg.robot_type)
    cams = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    print(f"wrote {cfg.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} episodes "
          f"({info['splits']}), {info['total_frames']} frames at {info['fps']} fps, cameras {cams or 'none'}")
    return info
