"""What one training step of a baseline costs on this machine: forward, backward and AdamW on one batch of random
windows, at the sizes of the given configs' ``model.init_args``, in fp32 and under bf16 autocast.

    python benchmarks/baseline_step_cost.py [--configs baselines/act_act_cpu.yaml baselines/act_dp_cpu.yaml]
        [--threads 1] [--repeats 3] [--episodes 50 --steps 400]

The observation is ACT sim's (qpos 14, one 3x96x128 camera: conf/act_cpu.yaml's table region) unless
``--camera`` says otherwise; the epoch estimate is episodes x steps windows over the config's windows per batch.
"""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

import torch
import yaml

REPO = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from bench_scan import interleaved  # noqa: E402  (median seconds of calls taken in turn, after a warm-up)
from mtil.baselines.act import ACTPolicy  # noqa: E402
from mtil.baselines.diffusion import DiffusionPolicy  # noqa: E402
from mtil.batch import ACTION, ACTION_VALID, OBS  # noqa: E402

POLICIES = {"mtil.baselines.act.ACTModule": ACTPolicy, "mtil.baselines.diffusion.DiffusionModule": DiffusionPolicy}


def build(config: Path, camera: list[int]) -> torch.nn.Module:
    model = yaml.safe_load(config.read_text())["model"]
    cls = POLICIES.get(model["class_path"])
    if cls is None:
        raise SystemExit(f"error: {config}: model.class_path {model['class_path']!r} is not a baseline ({', '.join(POLICIES)})")
    known = inspect.signature(cls).parameters
    policy = cls({"qpos": [14], "top": camera}, 14, **{k: v for k, v in model["init_args"].items() if k in known})
    ones = torch.ones(14)
    policy.normalizer.set_stats({"qpos": {"mean": 0 * ones, "std": ones},
                                 "action": {"mean": 0 * ones, "std": ones, "min": -ones, "max": ones}})
    return policy


def step_fn(policy: torch.nn.Module, bf16: bool):
    w = policy.window
    n = w.batch_size
    batch = {OBS: {"qpos": torch.randn(n, w.obs_steps, 14),
                   "top": torch.randint(0, 255, (n, w.obs_steps, *policy.obs_spec["top"]), dtype=torch.uint8)},
             ACTION: torch.randn(n, w.action_steps, 14), ACTION_VALID: torch.ones(n, w.action_steps, dtype=torch.bool)}
    opt = torch.optim.AdamW(policy.parameters())

    def step() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = policy.loss(batch)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()

    return step


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["baselines/act_act_cpu.yaml", "baselines/act_dp_cpu.yaml"],
                   help="relative to conf/")
    p.add_argument("--camera", nargs=3, type=int, default=[3, 96, 128])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--steps", type=int, default=400)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(f"| config | windows per step | s per step, fp32 | s per step, bf16 autocast | steps per epoch | epoch, fp32 |\n"
          f"|---|---:|---:|---:|---:|---:|")
    for name in args.configs:
        torch.manual_seed(0)
        policy = build(REPO / "conf" / name, args.camera)
        fp32, bf16 = interleaved([step_fn(policy, False), step_fn(policy, True)], args.repeats, "cpu")
        per_epoch = -(-args.episodes * args.steps // policy.window.batch_size)
        print(f"| `{name}` | {policy.window.batch_size} | {fp32:.2f} | {bf16:.2f} | {per_epoch} | "
              f"{fp32 * per_epoch / 60:.0f} min |", flush=True)
    print(f"\n{torch.get_num_threads()} thread(s), torch {torch.__version__}, CPU capability "
          f"{torch.backends.cpu.get_cpu_capability()}")


if __name__ == "__main__":
    main()
