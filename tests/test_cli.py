"""The training service end to end through the real CLI (``cli_main``), in a temporary working directory."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import REPO, mlflow_client, tiny_fit_args
from datamodules.episodes import write_episode
from mtil.cli import cli_main, main


def runs(client):
    exps = [e.experiment_id for e in client.search_experiments()]
    return client.search_runs(exps)


def last_ckpts(root: Path) -> list[Path]:
    return sorted(root.glob("*/last.ckpt"))


def test_fit_logs_run_and_resume_continues_it(workdir):
    cli_main(tiny_fit_args(epochs=2))
    client = mlflow_client()
    (run,) = runs(client)
    rid = run.info.run_id
    assert "val/loss" in run.data.metrics and "train/loss_step" in run.data.metrics
    arts = {a.path for a in client.list_artifacts(rid)}
    assert {"config.yaml", "normalization.json", "environment.json", "checkpoints"} <= arts
    uploaded = {a.path for a in client.list_artifacts(rid, "checkpoints")}
    assert "checkpoints/last" in uploaded and 2 <= len(uploaded) <= 3  # the kept ones only: best two and last
    assert run.data.params["model.backbone.d_model"] == "16"
    best = run.data.tags["best_checkpoint"]
    assert best.startswith("checkpoints/epoch") and int(run.data.tags["best_epoch"]) in (0, 1)
    assert any(a.path == best for a in client.list_artifacts(rid, best.rsplit("/", 1)[0]))
    steps_before = [m.step for m in client.get_metric_history(rid, "val/loss")]
    ckpt_dir = workdir / "checkpoints" / "memory_cue" / rid
    assert (ckpt_dir / "last.ckpt").is_file()
    assert torch.load(ckpt_dir / "last.ckpt", weights_only=False)["mtil_mlflow"]["run_id"] == rid

    cli_main(tiny_fit_args(epochs=4, extra=["--ckpt_path", "last"]))
    (run2,) = runs(client)  # no new run
    assert run2.info.run_id == rid and run2.info.status == "FINISHED"
    steps_after = [m.step for m in client.get_metric_history(rid, "val/loss")]
    assert len(steps_after) == 4 and steps_after[:2] == steps_before and steps_after[2] > steps_before[-1]
    # metric steps are optimizer steps done: two more epochs of as many steps double it
    assert torch.load(ckpt_dir / "last.ckpt", weights_only=False)["global_step"] == 2 * steps_before[-1]

    # resuming by MLflow run id works too
    cli_main(tiny_fit_args(epochs=5, extra=["--ckpt_path", rid]))
    assert len(runs(client)) == 1
    assert len(client.get_metric_history(rid, "val/loss")) == 5


def final_weights(root: Path) -> dict[str, torch.Tensor]:
    (path,) = last_ckpts(root)
    return torch.load(path, weights_only=False)["state_dict"]


def assert_identical(a, b, where: str) -> None:
    """Nested checkpoint parts equal exactly (tensors bit for bit)."""
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_identical(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def metric_history(client, run_id):
    """{(key, step, value)} of a run, timing metrics excepted, and the (key, step) pairs logged twice."""
    from collections import Counter

    from mtil.tracking import is_timing

    triples, counts = set(), Counter()
    for key in client.get_run(run_id).data.metrics:
        if not is_timing(key):
            for m in client.get_metric_history(run_id, key):
                triples.add((m.key, m.step, m.value))
                counts[(m.key, m.step)] += 1
    return triples, [k for k, n in counts.items() if n > 1]


def test_interrupted_then_resumed_equals_uninterrupted(workdir):
    """With dropout, observation-noise augmentation and a loader worker: stopped after 2 epochs and resumed to 4,
    the weights, optimizer and scheduler equal an uninterrupted 4-epoch run's bit for bit, and so does the MLflow
    metric history (as a set of (key, step, value), no (key, step) twice)."""
    # (no rollout callback: the 2-epoch fit is a finished one, whose fit-end rollouts the 4-epoch run does not have)
    random_bits = ["--model.backbone.dropout", "0.2", "--data.init_args.augment_noise", "0.2", "--data.init_args.num_workers", "1",
                   "--trainer.callbacks=[]"]
    cli_main(tiny_fit_args(epochs=4, extra=random_bits + ["--checkpoint.root_dir", "ck_full"]))
    cli_main(tiny_fit_args(epochs=2, extra=random_bits + ["--checkpoint.root_dir", "ck_resumed"]))
    cli_main(tiny_fit_args(epochs=4, extra=random_bits + ["--checkpoint.root_dir", "ck_resumed", "--ckpt_path", "last"]))
    (full,) = last_ckpts(workdir / "ck_full")
    (resumed,) = last_ckpts(workdir / "ck_resumed")
    a, b = torch.load(full, weights_only=True), torch.load(resumed, weights_only=True)
    for part in ("state_dict", "optimizer_states", "lr_schedulers"):
        assert_identical(a[part], b[part], part)
    client = mlflow_client()
    h_full, dup_full = metric_history(client, full.parent.name)
    h_resumed, dup_resumed = metric_history(client, resumed.parent.name)
    # best/val_loss is logged with the best model at the end of each fit: the finished 2-epoch fit logged one more
    fit_end = {t for t in h_resumed if t[0] == "best/val_loss" and t not in h_full}
    assert len(fit_end) == 1 and {t for t in h_full if t[0] == "best/val_loss"} <= h_resumed
    assert h_full == h_resumed - fit_end and not dup_resumed and not dup_full
    assert any(k == "train/loss_step" for k, _, _ in h_full)


def test_user_errors_are_short_and_name_the_key(workdir):
    with pytest.raises(SystemExit) as e:
        cli_main(tiny_fit_args(extra=["--model.backbone.d_modle", "8"]))
    text = str(e.value.code)
    assert "d_modle" in text and "did you mean --model.backbone.d_model?" in text and len(text.splitlines()) <= 7
    bad = workdir / "bad.yaml"
    bad.write_text(yaml.safe_dump({"base": str(REPO / "conf" / "memory.yaml"), "model": {"backbone": {"d_stat": 1}}}))
    with pytest.raises(SystemExit) as e:
        cli_main(["fit", "--config", str(bad)])
    assert "d_stat" in str(e.value.code) and "did you mean --model.backbone.d_state?" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        cli_main(tiny_fit_args(extra=["--data.init_args.num_episodez", "3"]))
    assert "did you mean --data.num_episodes?" in str(e.value.code) and len(str(e.value.code).splitlines()) <= 7
    with pytest.raises(SystemExit) as e:
        cli_main(tiny_fit_args(extra=["--model.lr", "fast"]))
    assert 'model.lr' in str(e.value.code) and "fast" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        cli_main(["fit", "--config", "no/such.yaml"])
    assert "no/such.yaml" in str(e.value.code) and len(str(e.value.code).splitlines()) <= 3


def episodes_config(workdir: Path, data_dir: str) -> Path:
    cfg = {
        "trainer": {"max_epochs": 1, "enable_progress_bar": False, "enable_model_summary": False},
        "checkpoint": {"root_dir": "checkpoints/episodes"},
        "data": {"class_path": "datamodules.episodes.EpisodeDataModule", "init_args": {"data_dir": data_dir, "batch_size": 2}},
        "model": {"chunk_size": 4, "backbone": {"d_model": 16, "n_layers": 1, "d_state": 8, "headdim": 8}},
    }
    path = workdir / "episodes.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_missing_data_directory_is_named(workdir):
    cfg = episodes_config(workdir, "no/such/dir")
    with pytest.raises(FileNotFoundError, match="no/such/dir"):
        cli_main(["fit", "--config", str(cfg)])


def test_checkpoint_of_other_dimensions_is_refused(workdir):
    cli_main(tiny_fit_args(epochs=1))
    (ckpt,) = last_ckpts(workdir / "checkpoints" / "memory_cue")
    before = ckpt.read_bytes()
    with pytest.raises(ValueError, match=r"last.ckpt: checkpoint was made for another model .*checkpoint \(.*\) vs model \("):
        cli_main(tiny_fit_args(epochs=2, extra=["--model.backbone.d_model", "32", "--ckpt_path", str(ckpt)]))
    assert ckpt.read_bytes() == before
    assert len(runs(mlflow_client())) == 1 or all(r.info.status != "RUNNING" for r in runs(mlflow_client()))


def test_non_finite_data_stops_at_setup_and_keeps_what_was_written(workdir):
    good, bad = workdir / "good", workdir / "bad"
    rng = np.random.default_rng(0)
    for d, poison in ((good, False), (bad, True)):
        d.mkdir()
        for i in range(4):
            state = rng.normal(size=(10, 3)).astype(np.float32)
            if poison and i == 1:
                state[3, 0] = np.inf
            write_episode(d / f"episode_{i}.hdf5", rng.normal(size=(10, 2)), {"qpos": state})
    cli_main(["fit", "--config", str(episodes_config(workdir, str(good)))])
    (ok_run,) = runs(mlflow_client())
    (ckpt,) = last_ckpts(workdir / "checkpoints" / "episodes")
    before = ckpt.read_bytes()
    with pytest.raises(ValueError, match=r"episode_1.hdf5: 'qpos' holds 1 non-finite values .* step 3\) in the training data"):
        cli_main(["fit", "--config", str(episodes_config(workdir, str(bad))), "--data.init_args.val_fraction", "0"])
    assert ckpt.read_bytes() == before
    client = mlflow_client()
    assert client.get_run(ok_run.info.run_id).info.status == "FINISHED"
    assert "val/loss" in client.get_run(ok_run.info.run_id).data.metrics
    failed = [r for r in runs(client) if r.info.run_id != ok_run.info.run_id]
    assert [r.info.status for r in failed] == ["FAILED"]


def test_help_lists_verbs(capsys):
    main(["--help"])
    out = capsys.readouterr().out
    for verb in ("fit", "validate", "test", "predict", "evaluate", "runs", "export-shards"):
        assert f"\n  {verb} " in out
    with pytest.raises(SystemExit, match="unknown verb"):
        main(["frobnicate"])


@pytest.mark.parametrize("config", sorted(p.name for p in (REPO / "conf").glob("*.yaml")))
def test_every_config_instantiates(workdir, config):
    args = ["--config", str(REPO / "conf" / config), "--trainer.logger", "false", "--model.encoder.pretrained", "false"]
    if config == "memory_shards.yaml":  # reads shards exported from memory.yaml, as its header says
        main(["export-shards", "--config", str(REPO / "conf" / "memory.yaml"), "--out", "data/shards/memory_cue",
              "--data.init_args.num_episodes", "6"])
    if config == "memory_lerobot.yaml":  # reads the LeRobot dataset exported from memory.yaml, as its header says
        main(["export-lerobot", "--config", str(REPO / "conf" / "memory.yaml"), "--out", "data/lerobot/memory_cue",
              "--data.init_args.num_episodes", "6"])
    if config == "lerobot.yaml":  # a downloaded ALOHA dataset: a small one in LeRobot's layout, with the same keys
        import numpy as np

        from datamodules.episodes import EpisodeDataModule, write_episode
        from datamodules.lerobot import export_lerobot

        (workdir / "aloha").mkdir()
        for i in range(3):
            write_episode(f"aloha/episode_{i}.hdf5", np.zeros((20, 14)), {"qpos": np.zeros((20, 14))},
                          {"top": np.zeros((20, 48, 64, 3), np.uint8)})
        export_lerobot(EpisodeDataModule("aloha", cameras=["top"], val_fraction=0.34), "data/lerobot/aloha_sim_insertion_human", fps=50)
        (workdir / "data/lerobot/aloha_sim_insertion_human/meta/mtil.json").unlink()  # as LeRobot's own datasets
    if config.startswith("libero_"):  # LIBERO's files cannot be downloaded here: two small ones in its layout
        from libero_files import write_libero_file

        suite = "libero_10" if config == "libero_long.yaml" else config.removesuffix(".yaml")
        for task in ("TASK_A", "TASK_B"):
            write_libero_file(f"data/libero/{suite}/{task}_demo.hdf5", task, demos=2, image_size=32, suite=suite)
    cli = cli_main(args, run=False)  # pretrained weights would need the network
    assert cli.model.policy is not None and cli.datamodule is not None


def test_validate_and_predict_from_checkpoint(workdir):
    cli_main(tiny_fit_args(epochs=1))
    (ckpt,) = last_ckpts(workdir / "checkpoints" / "memory_cue")
    base = tiny_fit_args()[1:]  # the same config, without the verb
    split = ["--data.init_args.val_fraction", "0.34"]
    cli = cli_main(["validate", *base, *split, "--ckpt_path", str(ckpt), "--data.init_args.batch_size", "3"])
    val = float(cli.trainer.callback_metrics["val/loss"])
    # test/loss (the same split) is weighted by valid pairs as val/loss: equal, whatever the batching
    cli = cli_main(["test", *base, *split, "--ckpt_path", str(ckpt), "--data.init_args.batch_size", "1"])
    assert float(cli.trainer.callback_metrics["test/loss"]) == pytest.approx(val, rel=1e-5)
    cli = cli_main(["predict", *base, "--ckpt_path", str(ckpt), "--trainer.logger", "false"])
    preds = cli.trainer.predict_loop.predictions
    assert preds and preds[0].ndim == 4 and preds[0].shape[2:] == (8, 2)  # (B, L, K, A)


@pytest.mark.parametrize("config, data", [
    ("act_insertion_lowdim.yaml", ["--data.init_args.data_dir", "data/ins", "--data.init_args.num_episodes", "2"]),
    ("act_lowdim.yaml", ["--data.init_args.data_dir", "data/cube", "--data.init_args.num_episodes", "2"]),
    ("robomimic_square.yaml", ["--data.init_args.path", "data/square.hdf5", "--data.init_args.generate_episodes", "2"]),
])
def test_paper_number_configs_generate_train_a_step_and_roll_out(workdir, config, data):
    """The configs whose defaults RESULTS §15b sets: their data is generated, a step trains, a rollout runs."""
    cli = cli_main(["fit", "--config", str(REPO / "conf" / config), "--trainer.logger", "false", "--trainer.max_steps", "1",
                    "--trainer.enable_progress_bar", "false", "--trainer.callbacks.episodes", "1",
                    "--trainer.callbacks.max_steps", "5", "--checkpoint.root_dir", "ck", *data])
    assert cli.trainer.global_step == 1
    rollouts = next(cb for cb in cli.trainer.callbacks if type(cb).__name__ == "RolloutCallback")
    assert rollouts.last["completed"] == 1 and rollouts.last["errors"] == 0
