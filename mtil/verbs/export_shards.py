"""``python -m mtil export-shards``: a config's training and validation trajectories as WebDataset shards.

    python -m mtil export-shards --config conf/robomimic_lift.yaml --out data/shards/lift [--shard-size 64]
        [--data.init_args.KEY VALUE ...]

The config is parsed as ``fit`` parses it (``base:`` chains, several ``--config`` files, overrides,
``--print_config``); only its ``data`` section is used. Train on the result with ``--data
datamodules.shards.ShardDataModule --data.init_args.path DIR`` or a config like ``conf/memory_shards.yaml``.
"""

from __future__ import annotations

import json
from typing import Any

from datamodules.base import instantiate
from datamodules.shards import export_shards
from mtil.verbs.config import namespace_spec, verb_config


def arguments(parser: Any) -> None:
    parser.add_argument("--out", type=str, default=None, help="directory to create (must not exist or be empty)")
    parser.add_argument("--shard-size", "--shard_size", dest="shard_size", type=int, default=64, help="trajectories per shard")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    _, cfg = verb_config("export-shards", list(argv or []), arguments)
    if not cfg.get("out"):
        raise SystemExit("error: python -m mtil export-shards: --out DIR is required")
    source = json.loads(json.dumps(namespace_spec(cfg.data), default=str))
    dm = instantiate(source, "data")
    index = export_shards(dm, cfg.out, cfg.shard_size, source=source)
    for split, shards in index["splits"].items():
        n, size = sum(s["count"] for s in shards), sum(s.get("bytes", 0) for s in shards)
        print(f"{split}: {n} trajectories in {len(shards)} shards, {size / 1e6:.1f} MB")
    print(f"wrote {cfg.out}")
    return index
