"""Scripted demonstrations written in the dataset layouts users already have: ACT's episode files, Robomimic
HDF5 files, and the memory tasks' episode files. The scripted experts live with their simulators in
``mtil.envs``; data modules call these through their ``generate()`` hook (``prepare_data``), and
``python -m mtil generate`` calls them directly. Every writer is atomic and resumable or all-or-nothing.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from tqdm import tqdm

from datamodules.episodes import episode_info, episode_path, list_episodes, write_episode

# per-step shapes of what ``generate_robomimic`` writes, so a config can be built before its file exists
GENERATED_SHAPES = {"robot0_eef_pos": (3,), "robot0_eef_quat": (4,), "robot0_gripper_qpos": (2,), "robot0_joint_pos": (7,),
                    "agentview_image": (84, 84, 3), "robot0_eye_in_hand_image": (84, 84, 3)}
OBJECT_DIM = {"Lift": 10, "PickPlaceCan": 14, "NutAssemblySquare": 14}
ROBOMIMIC_LOWDIM = ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"]
MEMORY_MANIFEST = "dataset.json"


# ---------------------------------------------------------------------------------------------------- memory
def generate_memory(out: str | Path, env_kwargs: Mapping[str, Any], episodes: int, gen_seed: int = 0) -> int:
    """The missing ones of ``episodes`` expert demonstrations of a memory task (episode i: seed ``gen_seed + i``).
    Refuses a directory made with other task settings (its ``dataset.json``). Returns how many were written."""
    from mtil.envs.memory import MemoryTaskEnv, run_expert

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MEMORY_MANIFEST
    want = {"generator": "memory", "env": dict(env_kwargs), "gen_seed": gen_seed}
    if manifest_path.exists():
        have = json.loads(manifest_path.read_text())
        if have != want:
            raise ValueError(f"{manifest_path}: this directory holds demonstrations made with {have}, but the config asks "
                             f"for {want}; choose another data_dir")
    else:
        tmp = manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(want, indent=1))
        tmp.replace(manifest_path)
    have_files = {p.name for p in list_episodes(out)}
    todo = [i for i in range(episodes) if episode_path(out, i).name not in have_files]
    if not todo:
        return 0
    print(f"Generating {len(todo)} {env_kwargs['task']!r} demonstrations in {out} ...")
    env = MemoryTaskEnv(**env_kwargs)
    for i in tqdm(todo, desc=f"memory/{env_kwargs['task']}", unit="episode"):
        obs, actions, info = run_expert(env, gen_seed + i)
        if not info["success"]:
            raise RuntimeError(f"memory expert failed on seed {gen_seed + i}; this is a bug")
        write_episode(episode_path(out, i), actions, {"state": obs}, info={"seed": gen_seed + i})
    return len(todo)


# ------------------------------------------------------------------------------------------------------- ACT
DEFAULT_COMPRESSION = "gzip"  # HDF5's standard filter: h5py (ACT's and robomimic's loaders) reads it transparently


def image_bytes(episodes: int, steps: int, cameras: Sequence[str], height: int, width: int) -> int:
    """The uncompressed size of the frames of ``episodes`` episodes (uint8 RGB)."""
    return episodes * steps * len(cameras) * height * width * 3


def gigabytes(n: float) -> str:
    return f"{n / 1e9:.1f} GB" if n >= 1e8 else f"{n / 1e6:.0f} MB"


def check_script_version(path: Path, task: str, info: Mapping[str, Any] | None = None) -> None:
    """Refuse an episode our generator wrote with an older version of ``task``'s script (``SCRIPT_VERSION``; an
    episode without the stamp is version 1). Episodes that are not ours (ACT's recordings) are not checked.
    ``info``: the episode's ``episode_info`` when the caller has read it already."""
    from mtil.envs.aloha_scripted import SCRIPT_VERSION

    info = episode_info(path) if info is None else info
    if not info:
        return
    stored, current = int(info.get("script", 1)), SCRIPT_VERSION.get(task, 1)
    if stored != current:
        raise ValueError(f"{path}: written by version {stored} of the {task} script, this checkout's is {current} "
                         f"(aloha_scripted.SCRIPT_VERSION): delete {path.parent} to generate the episodes again, or "
                         f"point data_dir at another directory")


def generate_act_episodes(task: str, episodes: int, out: str | Path, cameras: Sequence[str] = ("top",), height: int = 480,
                          width: int = 640, compression: str | None = DEFAULT_COMPRESSION, env_state: bool = True,
                          seed: int = 0, max_attempts: int | None = None, fast_render: bool = False,
                          roi: Sequence[int] | None = None) -> dict[str, Any]:
    """Write ``episodes`` successful scripted episodes to ``out``, continuing after those already there.
    Frames are rendered as ACT's recordings are (shadows, multisampling) unless ``fast_render``; the image
    datasets are gzip-compressed unless ``compression`` is None ("none" on the command line). Before it starts it
    prints the frames' uncompressed size (and stops when that cannot fit the disk uncompressed), after the first
    episode the size it projects on disk. ``roi`` (top, left, height, width) stores only that region of each
    ``height`` x ``width`` frame (``AlohaEnv``'s ``roi``).

    Failed replays are not written (ACT's criterion: max reward 4). Returns counts, success rate and timing, and
    for ``sim_sequential_insertion`` the reasons of the failed attempts. Its episodes also store ``/stage``, the
    number of stages reached by each step.
    """
    from mtil.envs.aloha import AlohaEnv, check_roi
    from mtil.envs.aloha_scripted import SCRIPT_VERSION, generate_demonstration

    roi = check_roi(roi, height, width)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    existing = list_episodes(out)
    next_seed = seed
    for p in existing:
        info = episode_info(p)
        check_script_version(p, task, info)
        if info and info.get("roi") != roi:
            raise ValueError(f"{p}: written with roi {info.get('roi')}, asked for {roi}; "
                             f"continue with the same region or write to another directory")
        next_seed = max(next_seed, int(info.get("seed", -1)) + 1)
    todo = episodes - len(existing)
    stats: dict[str, Any] = {"task": task, "written": 0, "attempts": 0, "already_there": len(existing), "seconds": 0.0,
                             "final_success": 0, "failures": {}}
    if todo <= 0:
        return stats
    from mtil.envs.aloha import TASK_LEN

    stored_h, stored_w = (roi[2], roi[3]) if roi else (height, width)
    raw = image_bytes(todo, TASK_LEN[task], cameras, stored_h, stored_w)
    free = shutil.disk_usage(out).free
    if cameras:
        where = f"{stored_h}x{stored_w}" + (f" (region {roi} of a {height}x{width} render)" if roi else "")
        print(f"act/{task}: {todo} episodes x {TASK_LEN[task]} steps x {len(cameras)} camera(s) at {where}: "
              f"{gigabytes(raw)} of frames uncompressed, written {compression or 'uncompressed'}; {gigabytes(free)} free "
              f"in {out}", flush=True)
        if compression is None and raw > free:
            raise OSError(f"{out}: {gigabytes(raw)} of uncompressed frames do not fit the {gigabytes(free)} free; "
                          f"compress (--compression gzip), lower --height/--width, or write elsewhere")
    max_attempts = max_attempts or 3 * todo + 10
    # the ee environment renders nothing; both are closed on the way out (gymnasium's with), while EGL is still up
    with AlohaEnv(task, mode="ee", fast_render=True) as ee_env, \
            AlohaEnv(task, cameras=cameras, height=height, width=width, fast_render=fast_render, roi=roi) as joint_env:
        t0 = time.perf_counter()
        bar = tqdm(total=todo, desc=f"act/{task}", unit="episode")
        index = len(existing)
        while stats["written"] < todo and stats["attempts"] < max_attempts:
            demo = generate_demonstration(task, next_seed, tuple(cameras), height, width, ee_env, joint_env)
            stats["attempts"] += 1
            if demo.success:
                lowdim = {"qpos": demo.qpos, "qvel": demo.qvel}
                if env_state:
                    lowdim["env_state"] = demo.env_state
                write_episode(episode_path(out, index), demo.action, lowdim, demo.images, compression=compression,
                              info={"seed": next_seed, "task": task, "max_reward": demo.max_reward, "final_reward": demo.final_reward,
                                    "fast_render": fast_render, "script": SCRIPT_VERSION.get(task, 1), **({"roi": roi} if roi else {})},
                              extra=None if demo.stage is None else {"stage": demo.stage})
                stats["final_success"] += int(demo.final_reward >= 4)
                stats["written"] += 1
                if stats["written"] == 1 and cameras:
                    size = episode_path(out, index).stat().st_size
                    stats["bytes_per_episode"] = size
                    tqdm.write(f"act/{task}: the first episode takes {gigabytes(size)} on disk: about {gigabytes(size * todo)} "
                               f"for the {todo}")
                index += 1
                bar.update(1)
            elif demo.failure:
                stats["failures"][demo.failure] = stats["failures"].get(demo.failure, 0) + 1
            bar.set_postfix(success=f"{stats['written'] / stats['attempts']:.0%}")
            next_seed += 1
    bar.close()
    stats["seconds"] = time.perf_counter() - t0
    stats["success_rate"] = stats["written"] / max(stats["attempts"], 1)
    stats["seconds_per_attempt"] = stats["seconds"] / max(stats["attempts"], 1)
    return stats


# ------------------------------------------------------------------------------------------------- Robomimic
def default_env_args(task: str, images: bool, fast_render: bool = False) -> dict[str, Any]:
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    kwargs = {
        "robots": ["Panda"], "controller_configs": load_composite_controller_config(robot="Panda"),
        "control_freq": 20, "reward_shaping": False, "has_renderer": False, "has_offscreen_renderer": images,
        "ignore_done": True, "use_object_obs": True, "use_camera_obs": images, "camera_depths": False,
    }
    if images:
        kwargs.update(camera_names=["agentview", "robot0_eye_in_hand"], camera_heights=84, camera_widths=84)
    args = {"env_name": task, "type": 1, "env_kwargs": kwargs, "env_version": robosuite.__version__}
    return {**args, "fast_render": True} if fast_render else args


def generated_keys(images: bool) -> list[str]:
    """The observation keys ``generate_robomimic`` writes (the cameras of ``default_env_args`` with ``images``)."""
    return [*ROBOMIMIC_LOWDIM, "robot0_joint_pos"] + (["agentview_image", "robot0_eye_in_hand_image"] if images else [])


def failed_stage(task: str, stage_success: Sequence[bool]) -> str:
    """The name of the first stage a failed episode did not reach (``STAGES`` of the robosuite wrapper)."""
    from mtil.envs.robosuite_env import STAGES

    return [*STAGES.get(task, ([],))[0], "success"][list(stage_success).index(False)]


# the action dimensions the scripted OSC policies steer: position (0-2) and yaw (5); roll and pitch stay 0
SCRIPTED_DIMS = [0, 1, 2, 5]


# With worker processes, each makes its env once and is replaced after this many attempts: a process that
# resets robosuite hundreds of times ages (over 155 Can demonstrations with images, each took 2x longer by the
# end and the process grew 2.4 -> 5.6 GB: RESULTS.md §12); a fresh one starts clean.
ATTEMPTS_PER_WORKER = 40
_worker: dict[str, Any] = {}


def scripted_attempt(env: Any, s: int, seed: int, keys: Sequence[str], action_noise: float,
                     clean_finish: bool) -> dict[str, Any]:
    """One scripted episode of ``env`` (a ``RobosuiteEnv``) from episode seed ``s``: ``success``, and either what
    a demonstration stores (``actions``, ``executed``, ``states``, ``rewards``, ``obs``, ``next_obs``) or the
    stage it ``missed``. ``seed`` is the generation's (with ``s``, it seeds the action noise)."""
    from mtil.envs.robosuite_scripted import scripted_actions

    obs, _ = env.reset(seed=s)
    acts = scripted_actions(env.raw)
    noise = np.random.default_rng([seed, s, 1])  # its own stream: the env seeds NumPy's global one
    rec: dict[str, list] = {k: [] for k in keys}
    nxt: dict[str, list] = {k: [] for k in keys}
    states, actions, executed, rewards, success, finishing, info = [], [], [], [], False, False, {}
    for _ in range(env.horizon):
        states.append(env.sim.get_state().flatten())
        a = next(acts)
        run = a.copy()
        if action_noise and not (clean_finish and finishing):
            run[SCRIPTED_DIMS] = np.clip(a[SCRIPTED_DIMS] + noise.normal(0.0, action_noise, len(SCRIPTED_DIMS)), -1, 1)
        for k in keys:
            rec[k].append(obs[k].transpose(1, 2, 0) if k.endswith("_image") else obs[k])
        obs, r, term, trunc, info = env.step(run)
        for k in keys:
            nxt[k].append(obs[k].transpose(1, 2, 0) if k.endswith("_image") else obs[k])
        actions.append(a)
        executed.append(run)
        before = info.get("stage_success", [False])[:-1]  # latched: the stages before success
        finishing = bool(before) and all(before)
        rewards.append(r)
        if term or trunc:
            success = info["success"]
            break
    if not success:
        return {"seed": s, "success": False, "missed": failed_stage(env.env_name, info.get("stage_success", [False]))}
    return {"seed": s, "success": True, "actions": np.asarray(actions, np.float64),
            "executed": np.asarray(executed, np.float64), "states": np.asarray(states), "rewards": np.asarray(rewards),
            "obs": {k: np.asarray(v) for k, v in rec.items()}, "next_obs": {k: np.asarray(v) for k, v in nxt.items()}}


def _worker_start(env_args: Mapping[str, Any], keys: Sequence[str]) -> None:
    import signal

    from mtil.envs.robosuite_env import RobosuiteEnv

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it keeps the partial file
    _worker.update(env=RobosuiteEnv(env_args, keys), keys=keys)


def _worker_attempt(s: int, seed: int, action_noise: float, clean_finish: bool) -> dict[str, Any]:
    return scripted_attempt(_worker["env"], s, seed, _worker["keys"], action_noise, clean_finish)


def scripted_attempts(env_args: Mapping[str, Any], keys: Sequence[str], seeds: Sequence[int], seed: int,
                      action_noise: float, clean_finish: bool, workers: int = 1) -> Iterator[dict[str, Any]]:
    """``scripted_attempt`` for each of ``seeds``, in order: in this process, or in ``workers`` processes
    (replaced by fresh ones after ``ATTEMPTS_PER_WORKER`` attempts each). The results are the same either way;
    closing the iterator ends the workers, and the attempts they were in."""
    if workers <= 1:
        from mtil.envs.robosuite_env import RobosuiteEnv

        env = RobosuiteEnv(env_args, keys)
        try:
            for s in seeds:
                yield scripted_attempt(env, s, seed, keys, action_noise, clean_finish)
        finally:
            env.close()
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from functools import partial

    attempt = partial(_worker_attempt, seed=seed, action_noise=action_noise, clean_finish=clean_finish)
    per_round = workers * ATTEMPTS_PER_WORKER  # fresh processes for each round (not max_tasks_per_child: with a
    for start in range(0, len(seeds), per_round):  # backlog it deadlocks on Python 3.11-3.13, cpython#115634)
        pool = ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"), _worker_start, (env_args, list(keys)))
        try:
            yield from pool.map(attempt, seeds[start:start + per_round])
        finally:  # attempts still running are not needed (enough demonstrations, or stopped): end them now
            for proc in list((getattr(pool, "_processes", None) or {}).values()):
                proc.terminate()
            pool.shutdown(wait=True, cancel_futures=True)


def generate_robomimic(task: str, episodes: int, out: str | Path, images: bool = False, seed: int = 0,
                       val_fraction: float = 0.1, max_attempts: int | None = None, action_noise: float = 0.0,
                       clean_finish: bool = True, fast_render: bool = False, workers: int = 1) -> dict[str, Any]:
    """Scripted demonstrations in the Robomimic layout, successful episodes only, written atomically.

    Progress is kept in ``.<name>.partial`` beside ``out`` (flushed after every attempt): a generation that was
    interrupted (Ctrl-C, a killed job, a session that ended) continues from there when run again with the same
    settings, with the same seeds, so its file equals an uninterrupted one's; other settings are refused, naming
    the partial file; a partial that cannot be read (killed while writing) is set aside and the generation starts
    over. ``out`` appears only when all is written (``os.replace``).

    ``action_noise`` > 0 collects them DART-style (Laskey et al. 2017): the executed action is the scripted one plus
    Gaussian noise of that standard deviation on the steered dimensions (``SCRIPTED_DIMS``, in the [-1, 1] action
    units), while ``actions`` keeps the scripted policy's own, corrective label; the perturbed states teach the
    learner to recover from its own drift. What was executed is kept in ``executed_actions``. With
    ``clean_finish`` the noise stops once the task's last stage before success is reached (Square: the nut over the
    peg), so the final placement is demonstrated unperturbed (on Square it made no measured difference to the
    learned policy: RESULTS.md §15b, S4 and S6).

    ``fast_render`` renders the camera frames without shadows and reflections (``env_args["fast_render"]``, which
    rollouts from the file then follow): a step with both cameras 2.2× cheaper on a CPU (RESULTS.md §12).

    ``workers`` > 1 runs the attempts in that many processes (``scripted_attempts``); the file is the same as
    with one, demonstration for demonstration.
    """
    if action_noise < 0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    env_args = default_env_args(task, images, fast_render)
    keys = generated_keys(images)
    settings = json.dumps({"task": task, "images": images, "seed": seed, "action_noise": action_noise,
                           "clean_finish": clean_finish, "env_args": env_args}, sort_keys=True)
    partial = out.with_name(f".{out.name}.partial")
    f = open_partial(partial, settings)
    stats = {"task": task, "written": 0, "attempts": 0, "failed_at": {}}  # failed attempts by the stage they missed
    stats.update(json.loads(f.attrs.get("progress", "{}")))
    if stats["written"]:
        print(f"{partial}: continuing after {stats['written']} demonstrations ({stats['attempts']} attempts)")
    t0 = time.perf_counter()
    max_attempts = max_attempts or 2 * episodes + 10
    data = f.require_group("data")
    bar = tqdm(total=episodes, initial=stats["written"], desc=f"robomimic/{task}", unit="episode")
    seeds = range(seed + stats["attempts"], seed + max_attempts) if stats["written"] < episodes else range(0)
    results = scripted_attempts(env_args, keys, seeds, seed, action_noise, clean_finish, workers)
    try:
        for res in results:
            stats["attempts"] += 1
            if not res["success"]:
                stats["failed_at"][res["missed"]] = stats["failed_at"].get(res["missed"], 0) + 1
            else:
                g = data.create_group(f"demo_{stats['written']}")
                g.attrs["num_samples"] = len(res["actions"])
                g.attrs["seed"] = res["seed"]
                g.create_dataset("actions", data=res["actions"])
                if action_noise:
                    g.create_dataset("executed_actions", data=res["executed"])
                for k in ("states", "rewards"):
                    g.create_dataset(k, data=res[k])
                dones = np.zeros(len(res["actions"]), np.int64)
                dones[-1] = 1
                g.create_dataset("dones", data=dones)
                for grp in ("obs", "next_obs"):
                    for k in keys:
                        g.create_dataset(f"{grp}/{k}", data=res[grp][k])
                stats["written"] += 1
                bar.update(1)
            f.attrs["progress"] = json.dumps({k: stats[k] for k in ("written", "attempts", "failed_at")})
            f.flush()
            if stats["written"] >= episodes:
                break
        bar.close()
        names = [f"demo_{i}" for i in range(stats["written"])]
        data.attrs["total"] = sum(int(data[n].attrs["num_samples"]) for n in names)
        data.attrs["env_args"] = json.dumps(env_args)
        data.attrs["action_noise"] = action_noise
        data.attrs["action_noise_clean_finish"] = clean_finish
        n_val = max(int(round(len(names) * val_fraction)), 1) if len(names) > 1 else 0
        rng = np.random.default_rng(seed)
        val = sorted(rng.choice(len(names), n_val, replace=False).tolist()) if n_val else []
        mask = f.require_group("mask")
        for split, members in (("valid", [names[i] for i in val]), ("train", [n for i, n in enumerate(names) if i not in val])):
            if split in mask:
                del mask[split]
            mask.create_dataset(split, data=np.array(members, dtype="S"))
        for k in ("progress", "mtil_generation"):
            del f.attrs[k]
        f.close()
        os.replace(partial, out)
    except BaseException:
        bar.close()
        if f.id.valid:
            f.close()
            print(f"generation stopped after {stats['written']} of {episodes} demonstrations; {partial} keeps them: "
                  f"run the same command again to continue", flush=True)
        raise
    finally:
        results.close()  # stops the workers
    stats["seconds"] = time.perf_counter() - t0
    stats["success_rate"] = stats["written"] / max(stats["attempts"], 1)
    stats["seconds_per_attempt"] = stats["seconds"] / max(stats["attempts"], 1)
    return stats


def open_partial(partial: Path, settings: str) -> h5py.File:
    """The partial file of an interrupted generation with these ``settings`` (opened to continue), or a new one.
    Another generation's partial is refused; one that cannot be read is moved aside (``.corrupt``)."""
    if partial.exists():
        try:
            f = h5py.File(partial, "a")
        except OSError as e:
            aside = partial.with_name(partial.name + ".corrupt")
            os.replace(partial, aside)
            print(f"{partial}: cannot be read ({str(e).splitlines()[0]}); moved to {aside.name}, starting over")
        else:
            if f.attrs.get("mtil_generation") == settings:
                # a demonstration being written when the process stopped is not in the progress: drop it
                done = json.loads(f.attrs.get("progress", "{}")).get("written", 0)
                for name in [n for n in f.get("data", {}) if int(n.split("_")[1]) >= done]:
                    del f["data"][name]
                return f
            f.close()
            raise ValueError(f"{partial}: an interrupted generation with other settings (task, images, seed, action "
                             f"noise or robosuite version differ): run that one again to finish it, or delete the "
                             f"file to start this one")
    f = h5py.File(partial, "w")
    f.attrs["mtil_generation"] = settings
    return f
