"""ACT and Diffusion Policy as baselines: windows of trajectories, their losses against hand-computed values, the
noise schedule against its published formula, a denoising loop that recovers an overfit action sequence, control
loops through the rollout code, and a policy swap in a config from the CLI."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from conftest import REPO, mlflow_client
from datamodules.base import WindowDataset, window_loader
from mtil.baselines import ACTModule, DiffusionModule, load_module, module_class
from mtil.baselines.act import ACTPolicy
from mtil.baselines.diffusion import EMA, DiffusionPolicy
from mtil.batch import ACTION, ACTION_VALID, INDEX, MASK, OBS, STEP, TRAJECTORY, WindowSpec, collate_windows
from mtil.cli import cli_main, main
from mtil.envs.memory import MemoryTaskEnv
from mtil.nn.act import act_l1, kl_divergence, sine_positions_2d
from mtil.nn.encoders import SpatialSoftmax
from mtil.rollout import control_aggregation, run_episodes


class Trajectories(torch.utils.data.Dataset):
    """Trajectory i has T_i steps; observation value = 100·i + t, action value = t."""

    def __init__(self, lengths):
        self.lengths_ = lengths

    def __len__(self):
        return len(self.lengths_)

    def lengths(self):
        return self.lengths_

    def __getitem__(self, i):
        t = torch.arange(self.lengths_[i], dtype=torch.float32)
        return {OBS: {"state": (100 * i + t)[:, None].repeat(1, 2)}, ACTION: t[:, None], INDEX: i}


def test_window_spec_matches_act_and_diffusion_policy_samplers():
    # ACT (imitate_episodes' EpisodicDataset): any start step, the chunk a_t.. with is_pad past the end
    act = WindowSpec(obs_steps=1, action_start=0, action_steps=5)
    assert list(act.steps(6)) == list(range(6))
    obs, acts, valid = act.indices(6, 4)
    assert obs.tolist() == [4] and acts.tolist() == [4, 5, 5, 5, 5] and valid.tolist() == [True, True, False, False, False]
    # Diffusion Policy (SequenceSampler, pad_before = n_obs - 1, pad_after = n_action - 1): horizon 16 from t - 1;
    # the last window of a 20-step episode starts at 20 - 16 + 7 = 11, i.e. t = 12
    dp = WindowSpec(obs_steps=2, action_start=-1, action_steps=16, pad_after=7)
    assert list(dp.steps(20))[-1] == 12 and list(dp.steps(20))[0] == 0
    obs, acts, valid = dp.indices(20, 0)
    assert obs.tolist() == [0, 0] and acts[:3].tolist() == [0, 0, 1] and not valid[0] and valid[1:].all()
    obs, acts, valid = dp.indices(20, 12)
    assert obs.tolist() == [11, 12] and acts[-1] == 19 and int((~valid).sum()) == 7


def test_window_dataset_items_and_batches():
    ds = WindowDataset(Trajectories([3, 5]), WindowSpec(obs_steps=2, action_start=0, action_steps=3, batch_size=4))
    assert len(ds) == 8
    item = ds[3 + 0]  # trajectory 1, t = 0
    assert item[TRAJECTORY] == 1 and item[STEP] == 0
    assert item[OBS]["state"][:, 0].tolist() == [100.0, 100.0]  # the first observation repeated
    assert item[ACTION][:, 0].tolist() == [0.0, 1.0, 2.0]
    batch = collate_windows([ds[j] for j in range(4)])
    assert batch[OBS]["state"].shape == (4, 2, 2) and batch[ACTION].shape == (4, 3, 1) and batch[MASK].all()
    assert batch[ACTION_VALID][2].tolist() == [True, False, False]  # t = 2 of a 3-step trajectory
    assert batch[INDEX].tolist() == [0, 1, 2, 3]
    loader = window_loader(ds, shuffle=True, seed=0, num_workers=0)
    epoch0 = [b[INDEX].tolist() for b in loader]
    loader.batch_sampler.set_epoch(1)
    epoch1 = [b[INDEX].tolist() for b in loader]
    assert sorted(sum(epoch0, [])) == list(range(8)) and epoch0 != epoch1  # every window once, reshuffled


def test_act_kl_and_masked_l1_equal_hand_computed_values():
    mu = torch.tensor([[0.5, -1.0], [0.0, 2.0]])
    logvar = torch.tensor([[0.0, math.log(4.0)], [math.log(0.25), 0.0]])
    # KL(N(mu, s²) || N(0, 1)) = 0.5 (s² + mu² - 1 - ln s²) per dim, summed over dims, mean over the batch
    per = [0.5 * (1 + 0.25 - 1 - 0) + 0.5 * (4 + 1 - 1 - math.log(4)), 0.5 * (0.25 + 0 - 1 - math.log(0.25)) + 0.5 * (1 + 4 - 1)]
    assert kl_divergence(mu, logvar).item() == pytest.approx(sum(per) / 2, rel=1e-6)
    pred = torch.tensor([[[1.0], [2.0], [3.0]]])
    target = torch.tensor([[[0.0], [0.0], [10.0]]])
    is_pad = torch.tensor([[False, False, True]])
    # ACT: padded entries zeroed, the sum divided by all B·K·A = 3 entries
    assert act_l1(pred, target, is_pad).item() == pytest.approx((1 + 2) / 3)


def test_sine_positions_2d_follow_detr():
    pos = sine_positions_2d(2, 3, 8)
    assert pos.shape == (6, 8)
    # token (row 1, col 2): y = 2/2·2π, x = 3/3·2π; the first channel of each half is sin(v / 1)
    assert pos[5, 0].item() == pytest.approx(math.sin(2 * math.pi), abs=1e-6)
    assert pos[5, 4].item() == pytest.approx(math.sin(2 * math.pi), abs=1e-6)
    assert pos[0, 1].item() == pytest.approx(math.cos(math.pi / 1), abs=1e-6)  # y = 1/2·2π = π, cos


def tiny_act(spec, action_dim, **kw):
    args = dict(chunk_size=4, hidden=32, ff=64, heads=4, enc_layers=1, vae_layers=1, latent_dim=8, windows_per_batch=4)
    return ACTPolicy(spec, action_dim, **{**args, **kw})


def window_batch(policy, dataset):
    ds = WindowDataset(dataset, policy.window)
    return collate_windows([ds[j] for j in range(min(len(ds), 6))])


def test_act_forward_backward_on_a_window_batch_with_padded_actions():
    policy = tiny_act({"state": [2]}, 1)
    batch = window_batch(policy, Trajectories([3, 4]))
    assert not batch[ACTION_VALID].all()  # windows near the end pad their chunk
    loss, count, pred, target, valid = policy.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and count == batch[ACTION_VALID].sum() and pred.shape == target.shape == (6, 4, 1)
    grads = [p.grad for p in policy.parameters() if p.requires_grad]
    assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    # padded targets do not matter
    changed = {**batch, ACTION: batch[ACTION].clone()}
    changed[ACTION][~batch[ACTION_VALID]] += 50.0
    torch.manual_seed(1)
    a = policy.loss(batch)[0]
    torch.manual_seed(1)
    b = policy.loss(changed)[0]
    assert a.item() != pytest.approx(0) and a.item() == pytest.approx(b.item())


def test_act_with_a_camera_runs_forward_and_backward():
    policy = tiny_act({"qpos": [3], "top": [3, 32, 32]}, 2, proprio_keys=["qpos"])
    batch = {OBS: {"qpos": torch.randn(2, 1, 3), "top": torch.randint(0, 255, (2, 1, 3, 32, 32), dtype=torch.uint8)},
             ACTION: torch.randn(2, 4, 2), ACTION_VALID: torch.ones(2, 4, dtype=torch.bool)}
    loss, *_ = policy.loss(batch)
    loss.backward()
    assert torch.isfinite(loss)
    chunk, _ = policy.step({k: v[:, 0] for k, v in batch[OBS].items()}, None)
    assert chunk.shape == (2, 4, 2)


def test_small_cnn_cameras_give_act_a_token_per_cell_and_dp_spatial_softmax_keypoints():
    """The CPU image configs: ACT reads the small CNN's 1/8-size feature map as one token per cell (ACT's design),
    Diffusion Policy pools it with a spatial softmax (its visual core); both train on a 96x128 frame."""
    spec = {"qpos": [3], "top": [3, 96, 128]}
    frames = torch.randint(0, 255, (2, 2, 3, 96, 128), dtype=torch.uint8)
    act = tiny_act(spec, 2, proprio_keys=["qpos"], image_backbone="small_cnn", pretrained=False, norm="group")
    tokens, pos = act.net.image_tokens(frames[:, 0].float() / 255)
    assert tokens.shape == (2, 12 * 16, 32) and pos.shape == (12 * 16, 32)
    dp = DiffusionPolicy(spec, 2, down_dims=[16, 32], step_dim=16, groups=4, image_backbone="small_cnn", image_features=8)
    assert dp.camera_features["top"](frames[:, 0]).shape == (2, 8)
    assert isinstance(dp.camera_features["top"].pool, SpatialSoftmax) and dp.camera_features["top"].proj.in_features == 64
    for policy, steps in ((act, 1), (dp, 2)):
        batch = {OBS: {"qpos": torch.randn(2, steps, 3), "top": frames[:, :steps]},
                 ACTION: torch.randn(2, policy.window.action_steps, 2),
                 ACTION_VALID: torch.ones(2, policy.window.action_steps, dtype=torch.bool)}
        loss = policy.loss(batch)[0]
        loss.backward()
        cnn = next(p for n, p in policy.named_parameters() if "backbone" in n)
        assert torch.isfinite(loss) and cnn.grad is not None and cnn.grad.abs().sum() > 0


def memory_env(render_mode=None):
    return MemoryTaskEnv(task="cue", delay=4)


def test_act_and_dp_control_loops_run_through_the_rollout_code():
    env = memory_env()
    spec = {k: list(v.shape) for k, v in env.observation_space.spaces.items()} if hasattr(env.observation_space, "spaces") \
        else {"state": list(env.observation_space.shape)}
    adim = env.action_space.shape[0]
    act = tiny_act(spec, adim)
    dp = DiffusionPolicy(spec, adim, down_dims=[16, 32], step_dim=16, groups=4, scheduler="ddim", inference_steps=3)
    assert control_aggregation(act).mode == "temporal"
    assert control_aggregation(dp).mode == "chunk" and control_aggregation(dp).query_every == 8
    calls = []
    orig = dp.sample
    dp.sample = lambda obs, generator=None: calls.append(1) or orig(obs, generator)
    for policy in (act, dp):
        results, _ = run_episodes(policy, memory_env, [1, 2], max_steps=17)
        assert all(r.error is None and r.length == 17 for r in results), [r.error for r in results]
    assert len(calls) == 3  # steps 0, 8, 16: one denoising per executed chunk, not per step


def test_dp_history_repeats_the_first_observation_then_slides():
    dp = DiffusionPolicy({"state": [1]}, 1, down_dims=[8, 16], step_dim=8, groups=4, inference_steps=2, scheduler="ddim")
    _, state = dp.step({"state": torch.tensor([[1.0]])}, None, predict=False)
    assert state["state"][0, :, 0].tolist() == [1.0, 1.0]
    _, state = dp.step({"state": torch.tensor([[2.0]])}, state, predict=False)
    assert state["state"][0, :, 0].tolist() == [1.0, 2.0]


def test_dp_noise_schedule_follows_the_squared_cosine_formula():
    dp = DiffusionPolicy({"state": [1]}, 1, down_dims=[8, 16], step_dim=8, groups=4)
    T = 100
    abar = lambda t: math.cos((t / T + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731 (Nichol & Dhariwal 2021)
    betas = [min(1 - abar(i + 1) / abar(i), 0.999) for i in range(T)]
    np.testing.assert_allclose(dp.noise.betas.numpy(), betas, rtol=1e-5)
    x, eps, t = torch.ones(1, 16, 1), torch.full((1, 16, 1), 0.5), torch.tensor([30])
    cum = float(np.prod([1 - b for b in betas[:31]]))
    expect = math.sqrt(cum) * 1.0 + math.sqrt(1 - cum) * 0.5
    assert dp.noise.add_noise(x, eps, t)[0, 0, 0].item() == pytest.approx(expect, rel=1e-5)


def test_dp_denoising_recovers_an_overfit_action_sequence():
    """One observation, one target sequence: after a short overfit, the reverse process (DDIM, 10 steps) returns it."""
    torch.manual_seed(0)
    dp = DiffusionPolicy({"state": [2]}, 2, obs_steps=2, horizon=8, n_action_steps=4, down_dims=[32, 64], step_dim=32,
                         groups=8, scheduler="ddim", inference_steps=10)
    target = torch.stack([torch.linspace(-1, 1, 8), torch.linspace(1, -1, 8).square()], dim=-1)[None]  # (1, 8, 2)
    batch = {OBS: {"state": torch.zeros(64, 2, 2)}, ACTION: target.expand(64, -1, -1)}
    opt = torch.optim.AdamW(dp.parameters(), lr=3e-3)
    for _ in range(300):
        loss, *_ = dp.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = dp.sample({"state": torch.zeros(4, 2, 2)}, generator=torch.Generator().manual_seed(0))
    assert (out - target).abs().max().item() < 0.15, (out - target).abs().max().item()


def test_ema_decay_follows_diffusion_policy():
    ema = EMA()
    assert ema.decay(0) == 0.0
    assert ema.decay(99) == pytest.approx(1 - 100 ** -0.75)
    assert ema.decay(10**9) == 0.9999


@pytest.mark.parametrize("config", sorted(p.name for p in (REPO / "conf" / "baselines").glob("*.yaml")))
def test_every_baseline_config_instantiates(workdir, config):
    extra = ["--model.pretrained", "false"] if "pretrained: true" in (REPO / "conf" / "baselines" / config).read_text() else []
    cli = cli_main(["--config", str(REPO / "conf" / "baselines" / config), "--trainer.logger", "false", *extra], run=False)
    assert type(cli.model) in (ACTModule, DiffusionModule)
    # the optimiser arguments are the config's, not the MTIL base config's (a class_path switch keeps same names)
    chain, todo = [], [REPO / "conf" / "baselines" / config]
    while todo:  # the config and its bases inside conf/baselines (not the MTIL configs they build on)
        path = todo.pop()
        chain.append(path.read_text())
        base = __import__("yaml").safe_load(chain[-1]).get("base", [])
        todo += [(path.parent / b).resolve() for b in ([base] if isinstance(base, str) else base)
                 if (path.parent / b).resolve().parent == REPO / "conf" / "baselines"]
    for key in ("lr:", "weight_decay:", "betas:", "warmup_steps:", "min_lr_ratio:"):
        assert any(key in text for text in chain), f"{config}: {key} must be given explicitly"


@pytest.mark.parametrize("config", ["memory_act.yaml", "memory_dp.yaml"])
def test_policy_swap_in_a_config_trains_and_evaluates_from_the_cli(workdir, config):
    base = ["--trainer.enable_progress_bar", "false", "--trainer.enable_model_summary", "false",
            "--data.init_args.num_episodes", "12", "--data.init_args.delay", "4", "--data.init_args.data_dir", "data/cue",
            "--trainer.callbacks.episodes", "2", "--checkpoint.root_dir", "ck"]
    cli = cli_main(["fit", "--config", str(REPO / "conf" / "baselines" / config), "--trainer.max_epochs", "1", *base])
    best = Path(cli.trainer.checkpoint_callback.best_model_path)
    ckpt = torch.load(best, map_location="cpu", weights_only=True)
    assert module_class(ckpt) is type(cli.model)
    summary = main(["evaluate", "--ckpt_path", str(best), "--episodes", "3", "--no_mlflow", "--output", "eval.json"]) or \
        __import__("json").loads(Path("eval.json").read_text())
    assert summary["completed"] == 3 and summary["errors"] == 0
    expected = "chunk" if config == "memory_dp.yaml" else "temporal"
    assert summary["aggregation"]["mode"] == expected
    assert summary["policy_overrides"] == {}
    # an inference setting changed on the command line: Diffusion Policy's sampler (the same weights)
    ddpm = ["--policy_set", "scheduler=ddpm", "--policy_set", "inference_steps=4"]
    evaluate = ["evaluate", "--ckpt_path", str(best), "--episodes", "2", "--no_mlflow"]
    if config == "memory_dp.yaml":
        from diffusers import DDIMScheduler, DDPMScheduler

        trained = load_module(best, ckpt)
        module = load_module(best, ckpt, settings={"scheduler": "ddpm", "inference_steps": 4})
        assert isinstance(trained.policy.sampler, DDIMScheduler) and trained.policy.inference_steps == 10
        assert isinstance(module.policy.sampler, DDPMScheduler) and module.policy.inference_steps == 4
        assert all(torch.equal(a, b) for a, b in zip(trained.state_dict().values(), module.state_dict().values()))
        summary = main([*evaluate[:-1], *ddpm, "--output", "ddpm.json"]) or \
            __import__("json").loads(Path("ddpm.json").read_text())
        assert summary["completed"] == 2 and summary["policy_overrides"] == {"scheduler": "ddpm", "inference_steps": 4}
        run = mlflow_client().get_run(summary["mlflow_run_id"])  # the MLflow run says which sampler it used
        assert run.info.run_name == f"evaluate-{best.stem}-scheduler=ddpm-inference_steps=4"
        assert run.data.params["policy_overrides"] == '{"scheduler": "ddpm", "inference_steps": 4}'
        for bad, says in (("horizon=8", "not an inference setting of DiffusionModule: 'horizon' (it has: scheduler, inference_steps)"),
                          ("inference_steps=1000", "inference_steps=1000 must be in [1, train_steps=100]"),
                          ("scheduler=euler", "scheduler must be 'ddpm' or 'ddim'")):
            with pytest.raises(SystemExit, match=__import__("re").escape(says)):
                main([*evaluate, "--policy_set", bad])
    else:  # ACT has no setting that leaves its weights valid
        with pytest.raises(SystemExit, match=r"not an inference setting of ACTModule: 'inference_steps', 'scheduler' \(it has: none\)"):
            main([*evaluate, *ddpm])


def test_compare_runs_resumes_and_prints_the_paper_table(workdir):
    """benchmarks/compare.py end to end at smoke size: the run is trained once and its kept checkpoint evaluated
    with and without ``--policy_set`` (two rows, two lines of the table); a second call reads both back and
    trains nothing."""
    import json
    import subprocess
    import sys

    cmd = [sys.executable, str(REPO / "benchmarks" / "compare.py"), "--tasks", "memory_cue", "--methods", "Diffusion Policy",
           "--seeds", "100", "--episodes", "2", "--workdir", str(workdir / "cmp"), "--policy_set", "inference_steps=3",
           "--quick", "--trainer.max_epochs", "1", "--data.init_args.num_episodes", "12", "--data.init_args.delay", "4",
           "--data.init_args.data_dir", str(workdir / "cue")]
    first = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-2000:]
    plain, again = [json.loads(x) for x in (workdir / "cmp" / "runs.jsonl").read_text().splitlines()]
    assert plain["policy_overrides"] == {} and again["policy_overrides"] == {"inference_steps": 3}
    assert plain["completed"] == 2 and again["completed"] == 2
    assert again["checkpoint"] == plain["checkpoint"] and again["fit"] == plain["fit"]
    assert again["evaluate"][-2:] == ["--policy_set", "inference_steps=3"]
    assert first.stdout.count("\n  python -m mtil fit ") == 1 and "python -m mtil evaluate --ckpt_path" in first.stdout
    assert "| Diffusion Policy | 2 |" in first.stdout and "| Diffusion Policy (inference_steps=3) | 2 |" in first.stdout
    # the table and its figure are artifacts of the comparison's parent run, the figure also in the work directory
    import mlflow

    parent = (workdir / "cmp" / "parent_run.txt").read_text().strip()
    client = mlflow.MlflowClient(f"sqlite:///{workdir / 'cmp' / 'mlflow.db'}")
    assert {a.path for a in client.list_artifacts(parent)} == {"comparison.md", "comparison.png"}
    assert client.get_run(parent).info.status == "FINISHED"
    table = Path(client.download_artifacts(parent, "comparison.md", str(workdir))).read_text()
    assert "| Diffusion Policy (inference_steps=3) | 2 |" in table
    assert (workdir / "cmp" / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    second = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert second.returncode == 0 and "(1 already done)" in second.stdout
    assert "[1/" not in second.stdout and "evaluated again" not in second.stdout
    assert len((workdir / "cmp" / "runs.jsonl").read_text().splitlines()) == 2


def compare_script():
    """benchmarks/compare.py as a module (it is a script, not part of the package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("compare", REPO / "benchmarks" / "compare.py")
    compare = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(compare)
    return compare


def test_compare_table_pools_several_files_and_refuses_a_run_held_twice(tmp_path):
    """``--table_from A B`` pools the rows of both files into one table; the same (method, settings, task, seed) in
    two files would be counted twice, so it stops naming both lines; a line that is not a run names its line."""
    import json

    compare = compare_script()
    run = {"method": "ACT", "task": "memory_cue", "seed": 100, "success": 0.5, "successes": 1, "completed": 2,
           "train_s": 10.0, "policy_overrides": {}}
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text(json.dumps(run) + "\n")
    b.write_text(json.dumps({**run, "seed": 200, "success": 1.0, "successes": 2}) + "\n\n"
                 + json.dumps({**run, "policy_overrides": {"query_every": 4}}) + "\n"
                 + json.dumps({**run, "task": "memory_sequence", "train_s": 30.0}) + "\n")
    rows = compare.read_runs([str(a), str(b)])
    assert [(r["seed"], r["policy_overrides"]) for r in rows] == [(100, {}), (200, {}), (100, {"query_every": 4}), (100, {})]
    # two tasks: each time says which task it is of
    assert "| ACT | 1 | 75.0% ± 35.4 (n=2; CI 30–95%) | 50.0% (n=1: seed 100; CI 9–91%) | memory_cue: 10 s; memory_sequence: 30 s |" in compare.table(rows)
    b.write_text(b.read_text() + json.dumps({**run, "success": 0.0}) + "\n")
    with pytest.raises(SystemExit, match=rf"ACT on memory_cue, seed 100, is in both {a}:1 and {b}:5"):
        compare.read_runs([str(a), str(b)])
    a.write_text('{"method": "ACT", "task": "memory_cue"}\n')
    with pytest.raises(SystemExit, match=rf"{a}:1: not a compare.py run \(KeyError"):
        compare.read_runs([str(a)])
    with pytest.raises(SystemExit, match="nowhere.jsonl: no such file"):
        compare.read_runs([str(tmp_path / "nowhere.jsonl")])


def test_compare_draws_its_table_with_intervals_and_seeds(tmp_path):
    """``--table_from ... --plot F`` draws what the table says: per (method, task) the mean of the seeds' rates and
    the pooled Wilson interval, a PNG written whole (no temporary file left beside it); ``--plot`` alone is refused."""
    import json
    import subprocess
    import sys

    compare = compare_script()
    run = {"method": "ACT", "task": "memory_cue", "seed": 100, "success": 0.5, "successes": 1, "completed": 2,
           "train_s": 10.0, "policy_overrides": {}}
    rows = [run, {**run, "seed": 200, "success": 1.0, "successes": 2},
            {**run, "method": "Diffusion Policy", "task": "memory_sequence", "success": 0.0, "successes": 0}]
    drawn = compare.plot(rows, tmp_path / "a.png")
    assert set(drawn) == {("ACT", "memory_cue"), ("Diffusion Policy", "memory_sequence")}
    act = drawn["ACT", "memory_cue"]
    assert act["rates"] == [0.5, 1.0] and act["mean"] == 0.75 and (act["k"], act["n"]) == (3, 4)
    assert (act["lo"], act["hi"]) == compare.wilson(3, 4) and 0.30 < act["lo"] < 0.31 and 0.95 < act["hi"] < 0.96
    assert (tmp_path / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    runs = tmp_path / "runs.jsonl"
    runs.write_text("".join(json.dumps(r) + "\n" for r in rows))
    script = [sys.executable, str(REPO / "benchmarks" / "compare.py")]
    out = subprocess.run([*script, "--table_from", str(runs), "--plot", str(tmp_path / "b.png")], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "| ACT | 1 | 75.0% ± 35.4 (n=2; CI 30–95%) | — |" in out.stdout and f"plot: {tmp_path / 'b.png'}" in out.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png", "b.png", "runs.jsonl"]
    refused = subprocess.run([*script, "--plot", str(tmp_path / "c.png")], capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and "--plot goes with --table_from" in refused.stderr
    assert not (tmp_path / "c.png").exists()


def test_every_compare_run_names_configs_that_exist():
    """Each (method, task) of benchmarks/compare.py points at config files in conf/ (a typo would surface only
    hours into a comparison)."""
    compare = compare_script()
    missing = [(m, t, f) for m, (_, tasks) in compare.METHODS.items() for t, argv in tasks.items()
               for f in argv if f.endswith(".yaml") and not (REPO / "conf" / f).is_file()]
    assert not missing, missing
    assert {"act_cube_image", "act_insertion_image"} <= set(compare.TASKS)


def test_dp_actions_are_range_normalised_as_its_sampler_assumes():
    """Diffusion Policy's sampler clips to [-1, 1]: its actions are scaled by the data's min and max, not z-scored."""
    dp = DiffusionPolicy({"state": [1]}, 2, down_dims=[8, 16], step_dim=8, groups=4)
    stats = {"state": {"mean": torch.zeros(1), "std": torch.ones(1)},
             "action": {"mean": torch.tensor([0.0, 5.0]), "std": torch.tensor([1.0, 1.0]),
                        "min": torch.tensor([-3.0, 5.0]), "max": torch.tensor([1.0, 5.0])}}
    dp.normalizer.set_stats(stats)
    out = dp.normalizer.normalize_action(torch.tensor([[-3.0, 5.0], [1.0, 5.0], [-1.0, 5.0]]))
    assert out[:, 0].tolist() == [-1.0, 1.0, 0.0] and out[:, 1].tolist() == [0.0, 0.0, 0.0]  # a constant dim: shifted only
    with pytest.raises(ValueError, match="needs their"):
        DiffusionPolicy({"state": [1]}, 2, down_dims=[8, 16], step_dim=8, groups=4).normalizer.set_stats(
            {"state": stats["state"], "action": {"mean": torch.zeros(2), "std": torch.ones(2)}})


def test_window_of_an_episode_file_reads_the_same_frames_as_the_whole_episode(tmp_path):
    from datamodules.episodes import EpisodeDataset, write_episode

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, (5, 8, 8, 3), dtype=np.uint8)
    path = write_episode(tmp_path / "episode_0.hdf5", rng.normal(size=(5, 2)), {"qpos": rng.normal(size=(5, 3))}, {"top": frames})
    ds = EpisodeDataset([path], ["qpos"], ["top"], 2)
    whole, steps = ds[0], np.array([0, 0, 3])
    part = ds.read_steps(0, steps)
    assert torch.equal(part[OBS]["top"], whole[OBS]["top"][steps]) and torch.equal(part[OBS]["qpos"], whole[OBS]["qpos"][steps])
    assert torch.equal(part[ACTION], whole[ACTION])
    windows = WindowDataset(ds, WindowSpec(obs_steps=2, action_steps=2))
    assert torch.equal(windows[0][OBS]["top"], whole[OBS]["top"][[0, 0]])  # the first read finds the camera
    assert torch.equal(windows[4][OBS]["top"], whole[OBS]["top"][[3, 4]])  # later ones read only the window


@pytest.mark.parametrize("config, data", [
    ("robomimic_lift_dp_cpu.yaml", ["--data.init_args.path", "data/lift.hdf5", "--data.init_args.generate_episodes", "2"]),
    ("robomimic_lift_act.yaml", ["--data.init_args.path", "data/lift.hdf5", "--data.init_args.generate_episodes", "2"]),
])
def test_baselines_on_robomimic_train_with_mlflow_logging(workdir, config, data):
    """With the MLflow logger on (as a user runs them): Diffusion Policy's ``horizon`` (16 predicted actions) and
    the Robomimic data's ``horizon`` (the rollout step limit) once clashed when Lightning merged the model's and
    the data's hyper-parameters, and every DP fit on Robomimic stopped before its first step."""
    cli = cli_main(["fit", "--config", str(REPO / "conf" / "baselines" / config), "--trainer.max_steps", "1",
                    "--trainer.enable_progress_bar", "false", "--trainer.callbacks.episodes", "1",
                    "--trainer.callbacks.max_steps", "3", "--checkpoint.root_dir", "ck", *data])
    assert cli.trainer.global_step == 1
    run = mlflow_client().get_run(cli.trainer.logger.run_id)
    assert run.data.params["data.path"] == "data/lift.hdf5" and run.info.status == "FINISHED"


def test_stage_table_gives_a_spread_only_over_several_seeds():
    """The stage table: mean ± std over seeds for each stage and overall; one seed has no spread, so none is shown
    (its row says n=1); the most common failure pools the seeds' counts."""
    compare = compare_script()
    run = {"method": "ACT", "task": "robomimic_square", "seed": 100, "success": 0.5, "successes": 1, "completed": 2,
           "train_s": 10.0, "policy_overrides": {}, "stage_success": [1.0, 0.5], "failures": {"stage 2 not reached": 1}}
    one = compare.stage_table([run], "robomimic_square")
    assert "| ACT (n=1) | 1 | 100% | 50% | 50% | stage 2 not reached (1 of 2) |" in one, one
    two = compare.stage_table([run, {**run, "seed": 200, "stage_success": [0.5, 0.0], "success": 0.0,
                                      "successes": 0, "failures": {"stage 1 not reached": 1, "stage 2 not reached": 1}}],
                              "robomimic_square")
    assert "| ACT (n=2) | 1 | 75% ± 35 | 25% ± 35 | 25% ± 35 | stage 2 not reached (2 of 4) |" in two, two
