"""Rollouts, the rollout callback and ``python -m mtil evaluate``."""

from __future__ import annotations

import json
import os
from functools import partial

import numpy as np
import pytest
import torch

from conftest import mlflow_client, tiny_fit_args
from mtil.cli import cli_main, main
from mtil.envs.memory import MemoryTaskEnv
from mtil.nn import BackboneConfig, EncoderConfig
from mtil.policy import MTILPolicy
from mtil.rollout import AggregationConfig, EpisodeResult, progress_text, run_episodes, run_episodes_parallel, summarize


class CrashingEnv(MemoryTaskEnv):
    """Raises on the 5th step."""

    def step(self, action):
        if self.t == 4:
            raise RuntimeError("simulator exploded")
        return super().step(action)


class DyingEnv(MemoryTaskEnv):
    def reset(self, **kw):
        os._exit(3)  # the worker process dies without a word


def tiny_policy() -> MTILPolicy:
    env = MemoryTaskEnv("cue", delay=4)
    bb = BackboneConfig(d_model=16, n_layers=1, d_state=8, headdim=8)
    p = MTILPolicy({"state": list(env.observation_space.shape)}, 2, chunk_size=4, backbone=bb, encoder=EncoderConfig(lowdim_hidden=16))
    p.normalizer.set_stats({"action": {"mean": torch.zeros(2), "std": torch.full((2,), 0.05)},
                            "state": {"mean": torch.zeros(12), "std": torch.ones(12)}})
    return p


@pytest.mark.parametrize("agg", [AggregationConfig(), AggregationConfig("chunk", query_every=2)])
def test_batched_rollouts_match_single_episodes(agg):
    p = tiny_policy()
    make = partial(MemoryTaskEnv, "cue", delay=4)
    batched, _ = run_episodes(p, make, [1, 2, 3], agg)
    singles = [run_episodes(p, make, [s], agg)[0][0] for s in (1, 2, 3)]
    assert [(r.length, r.ret, r.success) for r in batched] == [(r.length, r.ret, r.success) for r in singles]


def test_episodes_run_in_groups_when_memory_is_short_with_the_same_results():
    """Environments are opened while memory is left: with none to spare every episode is its own group, and the
    results (and the recorded first episode) are those of one lockstep batch."""
    p = tiny_policy()
    open_now, most = [0], [0]

    class Counted(MemoryTaskEnv):
        def __init__(self, **kw):
            super().__init__("cue", delay=4, **kw)
            open_now[0] += 1
            most[0] = max(most[0], open_now[0])

        def close(self):
            open_now[0] -= 1
            super().close()

    together, frames = run_episodes(p, Counted, [1, 2, 3, 4], record_first=True)
    assert most[0] == 4 and open_now[0] == 0  # memory to spare: one group of four
    most[0] = 0
    grouped, grouped_frames = run_episodes(p, Counted, [1, 2, 3, 4], record_first=True, reserve_bytes=1 << 60)
    assert [r.seed for r in grouped] == [1, 2, 3, 4] and most[0] == 1 and open_now[0] == 0
    assert [(r.length, r.ret, r.success) for r in grouped] == [(r.length, r.ret, r.success) for r in together]
    assert len(frames) == len(grouped_frames) > 1 and all(np.array_equal(a, b) for a, b in zip(frames, grouped_frames))


def test_crashing_env_is_reported_not_raised():
    p = tiny_policy()
    results, _ = run_episodes(p, partial(CrashingEnv, "cue", delay=4), [0, 1])
    assert all(r.error and "simulator exploded" in r.error for r in results)
    s = summarize(results)
    # errored episodes are no result at all: not a 0 % success
    assert s["errors"] == 2 and s["completed"] == 0 and s["success_rate"] is None and s["success_ci95"] is None


def test_progress_counts_running_episodes_that_are_successful_now():
    """Episodes that run to the horizon (ALOHA's) count as successful while they are, not only once ended; an
    episode that errored never counts."""
    results = [EpisodeResult(0, success=True), EpisodeResult(1), EpisodeResult(2, success=True, error="step: boom"),
               EpisodeResult(3, success=True)]
    assert progress_text(results, [True, True, False, False]) == "2/4 episodes done, 2 successful now"
    assert progress_text(results, [True, True, True, True]) == "0/4 episodes done, 2 successful now"


def test_success_rate_counts_only_completed_episodes():
    s = summarize([EpisodeResult(0, success=True), EpisodeResult(1, success=False), EpisodeResult(2, error="boom")])
    assert s["completed"] == 2 and s["errors"] == 1 and s["success_rate"] == 0.5


def test_failures_without_a_reason_are_counted_by_the_first_stage_missed():
    s = summarize([EpisodeResult(0, stage_success=[True, True, False, False]), EpisodeResult(1, stage_success=[True, False, False, False]),
                   EpisodeResult(2, stage_success=[True, True, False, False]), EpisodeResult(3, stage_success=[False]),
                   EpisodeResult(4, stage_success=[False], failure="dropped it"), EpisodeResult(5, success=True, stage_success=[True])])
    assert s["failures"] == {"stage 3 not reached": 2, "stage 2 not reached": 1, "stage 1 not reached": 1, "dropped it": 1}


def test_dead_worker_is_reported_with_its_exit():
    p = tiny_policy()
    results, _ = run_episodes_parallel(p, partial(DyingEnv, "cue"), [0, 1], num_workers=1, timeout_s=60)
    assert all(r.error and "worker failed" in r.error for r in results)


def test_workers_give_the_same_results():
    p = tiny_policy()
    make = partial(MemoryTaskEnv, "cue", delay=4)
    here, _ = run_episodes_parallel(p, make, [5, 6, 7], num_workers=0)
    there, _ = run_episodes_parallel(p, make, [5, 6, 7], num_workers=2, timeout_s=120)
    assert [(r.seed, r.length, r.success) for r in here] == [(r.seed, r.length, r.success) for r in there]


def test_summary_confidence_interval():
    s = summarize([EpisodeResult(i, success=i < 8) for i in range(10)])
    assert s["success_rate"] == 0.8
    lo, hi = s["success_ci95"]
    assert lo == pytest.approx(0.490, abs=1e-3) and hi == pytest.approx(0.943, abs=1e-3)  # Wilson interval


ROLLOUT = ["--trainer.callbacks+=callbacks.rollout.RolloutCallback", "--trainer.callbacks.every_n_epochs=1",
           "--trainer.callbacks.episodes=4"]


def test_callback_logs_to_mlflow_and_evaluate_writes_json(workdir):
    cli_main(tiny_fit_args(epochs=2))  # memory.yaml already has the rollout callback (every 10 epochs + at the end)
    client = mlflow_client()
    (run,) = client.search_runs([e.experiment_id for e in client.search_experiments()])
    for key in ("rollout/success_rate", "rollout/mean_return", "rollout/mean_length", "rollout/stage_0_success", "rollout/errors"):
        assert key in run.data.metrics, key
    assert run.data.metrics["rollout/errors"] == 0
    assert [a.path for a in client.list_artifacts(run.info.run_id, "rollouts")] == ["rollouts/epoch_002.mp4"]

    out = workdir / "eval" / "summary.json"
    main(["evaluate", "--ckpt_path", "last", "--checkpoint_root", "checkpoints/memory_cue", "--episodes", "6",
          "--seed", "0", "--output", str(out), "--set", "delay=6"])
    summary = json.loads(out.read_text())
    assert summary["episodes"] == 6 and 0 <= summary["success_rate"] <= 1 and len(summary["success_ci95"]) == 2
    assert summary["overrides"] == {"delay": 6}
    child = client.get_run(summary["mlflow_run_id"])
    assert child.data.tags["mlflow.parentRunId"] == run.info.run_id
    assert child.data.metrics["eval/success_rate"] == summary["success_rate"]


def test_crashing_env_in_callback_does_not_stop_training(workdir, monkeypatch):
    from datamodules.memory import MemoryDataModule

    monkeypatch.setattr(MemoryDataModule, "env_factory", lambda self: partial(CrashingEnv, **self.env_kwargs))
    with pytest.warns(UserWarning, match="simulator exploded"):
        cli_main(tiny_fit_args(epochs=2))
    client = mlflow_client()
    (run,) = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert run.info.status == "FINISHED"
    assert run.data.metrics["rollout/errors"] > 0 and "val/loss" in run.data.metrics


def test_failing_video_does_not_fail_the_run(workdir, monkeypatch):
    import callbacks.rollout as rollout_mod

    def broken(*a, **k):
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(rollout_mod, "write_video", broken)
    with pytest.warns(UserWarning, match="could not write or log the video"):
        cli_main(tiny_fit_args(epochs=1))
    client = mlflow_client()
    (run,) = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert run.info.status == "FINISHED" and "rollout/success_rate" in run.data.metrics
