"""Closed-loop episodes of a policy: env -> policy.step -> aggregator -> env, batched over episodes.

All episodes of a call run in lockstep: one batched ``policy.step`` per time step for every live episode, one
``ActionAggregator`` over the batch. The recurrent state sees every observation, also on steps where chunk
execution does not use a new chunk (the history is the point of MTIL). Used by the rollout callback and by
``python -m mtil evaluate``; ``run_episodes_parallel`` spreads seeds over worker processes with a deadline.
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import multiprocessing as mp
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import psutil
import torch
from torch import Tensor
from tqdm import tqdm

from mtil.aggregation import ActionAggregator

EnvFactory = Callable[..., Any]  # (render_mode=None) -> gymnasium.Env


class Policy(Protocol):
    """What rollouts need of a policy (``MTILPolicy`` is one; any ``nn.Module`` with these members plugs in).

    ``init_kwargs`` rebuilds the policy in a worker process as ``type(policy)(**policy.init_kwargs)``.
    ``step(obs, state, predict=False)`` only advances the state (no chunk is needed at that step: a policy may
    skip its prediction, e.g. Diffusion Policy's denoising, and return None). A policy may carry
    ``default_aggregation`` (``AggregationConfig``'s fields), used when the caller chooses none.
    """

    obs_spec: Mapping[str, Sequence[int]]
    chunk_size: int
    init_kwargs: dict[str, Any]

    def init_state(self, batch_size: int, device: torch.device | None = None) -> Any: ...

    def step(self, obs: Mapping[str, Tensor], state: Any, predict: bool = True) -> tuple[Tensor | None, Any]: ...


def check_env(factory: Callable[..., Any], hint: str = "") -> None:
    """Start the rollout environment once (one reset) before anything is trained, so that a missing simulator
    stops the run now with a message saying what configures it, instead of every later rollout erroring."""
    try:
        env = factory()
        try:
            env.reset(seed=0)
        finally:
            env.close()
    except Exception as e:  # noqa: BLE001 - any failure to start is the user's to fix; say what and where
        text = str(e).strip().splitlines()
        raise RuntimeError(
            f"the rollout environment cannot start ({type(e).__name__}: {text[-1][:300] if text else ''})"
            + (f"; {hint}" if hint else "")
        ) from e


def episode_seeds(seed: int, episodes: int) -> list[int]:
    """Evaluation seeds drawn from ``seed``: disjoint in practice from the small seeds demonstrations use."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(episodes, dtype=np.uint32)]


@dataclass
class AggregationConfig:
    """How chunks become actions in control (see ``mtil.aggregation``)."""

    mode: Literal["temporal", "chunk"] = "temporal"
    m: float = 0.01
    query_every: int | None = None


def control_aggregation(policy: Any, given: AggregationConfig | None = None) -> AggregationConfig:
    """The aggregation asked for, else the policy's own (``default_aggregation``: e.g. Diffusion Policy executes
    8-step chunks), else ACT's temporal ensembling."""
    if given is not None:
        return given
    return AggregationConfig(**dict(getattr(policy, "default_aggregation", None) or {}))


@dataclass
class EpisodeResult:
    seed: int
    success: bool = False
    stage_success: list[bool] = field(default_factory=list)
    ret: float = 0.0
    length: int = 0
    error: str | None = None
    flags: dict[str, bool] = field(default_factory=dict)  # other boolean outcomes in info, e.g. final_success
    failure: str | None = None  # the environment's reason for a failure so far (``info["failure"]``), if it gives one


def obs_for_policy(obs: Any, policy: Policy) -> dict[str, np.ndarray]:
    """Environment observation -> {policy key: array}. A bare array feeds a policy with a single vector key."""
    if isinstance(obs, Mapping):
        return {k: np.asarray(obs[k]) for k in policy.obs_spec}
    keys = list(policy.obs_spec)
    if len(keys) != 1:
        raise ValueError(f"environment returned an array but the policy expects keys {keys}")
    return {keys[0]: np.asarray(obs)}


def memory_reserve() -> int:
    """Bytes of memory ``run_episodes`` leaves free when it opens environments: half of what is available when
    it starts (the rest of the machine — a fit, other jobs — keeps room to grow), and at least 2 GB."""
    return max(2 * 1024**3, psutil.virtual_memory().available // 2)


def run_episodes(
    policy: Policy,
    make_env: EnvFactory,
    seeds: Sequence[int],
    aggregation: AggregationConfig | None = None,
    max_steps: int | None = None,
    record_first: bool = False,
    deadline: float | None = None,
    progress: str | None = None,
    reserve_bytes: int | None = None,
) -> tuple[list[EpisodeResult], list[np.ndarray]]:
    """Run one episode per seed; returns the results and, if ``record_first``, the frames of the first episode.

    The episodes run in lockstep, one batched policy step for all of them, in as many groups as memory needs:
    environments are opened one after another while more than ``reserve_bytes`` (default ``memory_reserve()``:
    half of what is available at the start) stay available, and the seeds left over run as the next group
    (rendering simulators can take 0.3 GB each: 50 Robomimic image environments at once took 18.7 GB).
    An environment that raises is reported in its ``EpisodeResult.error``; the other episodes go on.
    ``deadline`` (a ``time.monotonic()`` value) stops every episode still running as a timeout.
    ``progress``: a bar with this title over the control steps, with the episodes done and how many are successful now.
    """
    reserve = memory_reserve() if reserve_bytes is None else reserve_bytes
    results: list[EpisodeResult] = []
    frames: list[np.ndarray] = []
    rest = [int(s) for s in seeds]
    group = 0
    while rest:
        group += 1
        part = f"{progress}, group {group}" if progress and group > 1 else progress
        done, recorded, rest = _run_group(policy, make_env, rest, aggregation, max_steps, record_first and group == 1,
                                          deadline, part, reserve)
        results += done
        frames = frames or recorded
    return results, frames


def progress_text(results: list[EpisodeResult], live: list[bool]) -> str:
    """The rollout bar's postfix: episodes ended, and how many are successful now — ended ones by their last step,
    running ones by this step (ALOHA's episodes run to the horizon, so "ended" alone says nothing until the end)."""
    ended = sum(not alive for alive in live)
    now = sum(r.success and r.error is None for r in results)
    return f"{ended}/{len(results)} episodes done, {now} successful now"


def _run_group(policy: Policy, make_env: EnvFactory, seeds: list[int], aggregation: AggregationConfig | None,
               max_steps: int | None, record_first: bool, deadline: float | None, progress: str | None,
               reserve: int) -> tuple[list[EpisodeResult], list[np.ndarray], list[int]]:
    """The episodes of the seeds that fit in memory, in lockstep: (their results, frames, the seeds left)."""
    agg_cfg = control_aggregation(policy, aggregation)
    policy = policy.eval()
    device = next(policy.parameters()).device
    envs: list[Any] = []
    obs: list[Any] = []
    live = []
    frames: list[np.ndarray] = []
    results: list[EpisodeResult] = []
    for i, seed in enumerate(seeds):
        if envs and psutil.virtual_memory().available < reserve:
            break  # the rest run once these have finished
        results.append(EpisodeResult(int(seed)))
        try:
            env = make_env(render_mode="rgb_array" if record_first and i == 0 else None)
            o, _ = env.reset(seed=int(seed))
            envs.append(env)
            obs.append(obs_for_policy(o, policy))
            live.append(True)
        except Exception as e:  # noqa: BLE001 - a broken environment must not stop the others
            results[i].error = f"reset: {type(e).__name__}: {e}"
            envs.append(None)
            obs.append(None)
            live.append(False)
    seeds, rest = seeds[: len(envs)], seeds[len(envs):]
    if not any(live):
        return results, frames, rest
    template = next(o for o in obs if o is not None)
    obs = [o if o is not None else template for o in obs]
    horizon = max_steps or max((getattr(e, "horizon", 0) or 0) for e in envs if e is not None) or 1000
    state = policy.init_state(len(seeds), device=device)
    agg = ActionAggregator(policy.chunk_size, agg_cfg.mode, agg_cfg.m, agg_cfg.query_every)
    if record_first and live[0]:
        frames.append(np.asarray(envs[0].render()))
    bar = tqdm(total=horizon, desc=progress, unit="step", leave=False, disable=progress is None)
    for _ in range(horizon):
        if not any(live):
            break
        if progress is not None:
            bar.set_postfix_str(progress_text(results, live), refresh=False)
            bar.update(1)
        if deadline is not None and time.monotonic() > deadline:
            for i in range(len(seeds)):
                if live[i]:
                    results[i].error, live[i] = "timeout", False
            break
        batch = {k: torch.as_tensor(np.stack([o[k] for o in obs]), device=device) for k in policy.obs_spec}
        query = agg.needs_query()
        chunk, state = policy.step(batch, state, predict=query)
        actions = agg(chunk if query else None).cpu().numpy()
        for i, env in enumerate(envs):  # environments in worker processes step concurrently
            if live[i] and hasattr(env, "step_async"):
                try:
                    env.step_async(actions[i])
                except Exception as e:  # noqa: BLE001
                    results[i].error = f"step: {type(e).__name__}: {e}"
                    live[i] = False
        for i, env in enumerate(envs):
            if not live[i]:
                continue
            try:
                o, r, terminated, truncated, info = env.step_wait() if hasattr(env, "step_async") else env.step(actions[i])
                obs[i] = obs_for_policy(o, policy)
                res = results[i]
                res.ret += float(r)
                res.length += 1
                res.success = bool(info.get("success", False))
                res.stage_success = [bool(s) for s in info.get("stage_success", [res.success])]
                res.flags = {k: bool(v) for k, v in info.items() if k.endswith("_success") and isinstance(v, (bool, np.bool_))}
                res.failure = info.get("failure") if isinstance(info.get("failure"), str) else None
                if record_first and i == 0:
                    frames.append(np.asarray(env.render()))
                if terminated or truncated:
                    live[i] = False
            except Exception as e:  # noqa: BLE001
                results[i].error = f"step: {type(e).__name__}: {e}"
                live[i] = False
    bar.close()
    for env in envs:
        if env is not None:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass
    return results, frames, rest


def _worker(policy_state: tuple[type, dict, dict], make_env: EnvFactory, seeds: list[int], agg: AggregationConfig,
            max_steps: int | None, timeout_s: float) -> list[EpisodeResult]:
    torch.set_num_threads(1)
    cls, kwargs, state_dict = policy_state
    policy = cls(**kwargs)
    policy.load_state_dict(state_dict)
    results, _ = run_episodes(policy, make_env, seeds, agg, max_steps, deadline=time.monotonic() + timeout_s)
    return results


def run_episodes_parallel(
    policy: Policy,
    make_env: EnvFactory,
    seeds: Sequence[int],
    aggregation: AggregationConfig | None = None,
    max_steps: int | None = None,
    num_workers: int = 0,
    timeout_s: float = 600.0,
    record_first: bool = False,
    progress: str | None = None,
) -> tuple[list[EpisodeResult], list[np.ndarray]]:
    """``run_episodes`` in this process (num_workers=0) or split over spawned worker processes.

    A worker that dies or outlives ``timeout_s`` is reported in the results of its episodes, never a hang.
    ``progress``: a bar with this title (over steps in this process, over episodes with workers).
    """
    aggregation = control_aggregation(policy, aggregation)
    seeds = [int(s) for s in seeds]
    deadline = time.monotonic() + timeout_s
    if num_workers <= 0:
        return run_episodes(policy, make_env, seeds, aggregation, max_steps, record_first, deadline, progress)
    frames: list[np.ndarray] = []
    head: list[EpisodeResult] = []
    if record_first and seeds:  # the recorded episode runs here, the rest in workers
        head, frames = run_episodes(policy, make_env, seeds[:1], aggregation, max_steps, True, deadline)
        seeds = seeds[1:]
    cpu_state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    parts = [p for p in np.array_split(np.array(seeds, dtype=np.int64), num_workers) if len(p)]
    results: dict[int, EpisodeResult] = {}
    pool = cf.ProcessPoolExecutor(max_workers=len(parts), mp_context=mp.get_context("spawn"))
    bar = tqdm(total=len(seeds), desc=progress, unit="episode", leave=False, disable=progress is None)
    try:
        futures = {pool.submit(_worker, (type(policy), policy.init_kwargs, cpu_state), make_env, p.tolist(), aggregation, max_steps,
                               max(deadline - time.monotonic(), 1.0)): p.tolist() for p in parts}
        for fut, part in futures.items():
            try:
                for r in fut.result(timeout=max(deadline - time.monotonic(), 0.1) + 30):
                    results[r.seed] = r
                bar.update(len(part))
                bar.set_postfix_str(f"{sum(r.success and r.error is None for r in results.values())} succeeded")
            except cf.TimeoutError:
                for s in part:
                    results[s] = EpisodeResult(s, error="timeout: worker did not finish")
            except Exception as e:  # noqa: BLE001 - includes BrokenProcessPool when a worker dies
                msg = f"worker failed: {type(e).__name__}: {e}"
                for s in part:
                    results[s] = EpisodeResult(s, error=msg)
    finally:
        bar.close()
        for proc in list(getattr(pool, "_processes", {}).values()):
            if proc.is_alive():
                proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
    return head + [results[s] for s in seeds], frames


def first_missed(stage_success: Sequence[bool]) -> str:
    """A failed episode's stopping point, 1-based like the stage columns: "stage 3 not reached"."""
    return f"stage {next((j for j, s in enumerate(stage_success) if not s), len(stage_success)) + 1} not reached"


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Success rate with a 95% Wilson interval, per-stage success, mean return and length, over the episodes that
    ran to the end; errored episodes are counted in ``errors`` and never as failures. With every episode errored,
    the rates are None (there is no result, not a 0 % one). ``failures`` counts the environment's reasons for the
    completed episodes that failed (``info["failure"]``; where it gives none, the first stage not reached)."""
    ok = [r for r in results if r.error is None]
    n = len(ok)
    k = sum(r.success for r in ok)
    p = k / n if n else None
    z = 1.959964
    ci = None
    if n:
        denom = 1 + z * z / n
        centre = (p + z * z / (2 * n)) / denom
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
        ci = [max(centre - half, 0.0), min(centre + half, 1.0)]
    n_stages = max((len(r.stage_success) for r in ok), default=0)
    stage = [sum(r.stage_success[j] for r in ok if len(r.stage_success) > j) / n for j in range(n_stages)] if n else []
    failures = Counter((r.failure or first_missed(r.stage_success)) for r in ok if not r.success)
    flag_names = sorted({k for r in ok for k in r.flags})
    flag_rates = {f"{k}_rate": sum(r.flags.get(k, False) for r in ok) / n for k in flag_names} if n else {}
    return {
        "episodes": len(results),
        "completed": n,
        "success_rate": p,
        **flag_rates,
        "success_ci95": ci,
        "stage_success": stage,
        "failures": dict(failures.most_common()),
        "mean_return": float(np.mean([r.ret for r in ok])) if ok else None,
        "mean_length": float(np.mean([r.length for r in ok])) if ok else None,
        "errors": len(results) - n,
        "error_messages": sorted({r.error for r in results if r.error})[:5],
        "episodes_detail": [asdict(r) for r in results],
    }
