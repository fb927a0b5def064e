# MTIL (full history) on a LeRobot dataset in a local folder (v3.0 or v2.x). Download one with the hub's own
# command-line tool (pip install huggingface_hub), then train, e.g. ALOHA sim insertion recorded by humans:
#   hf download --repo-type dataset lerobot/aloha_sim_insertion_human --local-dir data/lerobot/aloha_sim_insertion_human
#   python -m mtil fit --config conf/lerobot.yaml
# These demonstrations were recorded in ACT's simulated insertion, which this project has: `env` names it and
# `rename` gives the features the names its observations have (qpos, top), so rollouts run in it.
# For another dataset set data.init_args.root and obs_keys (its meta/info.json lists the features), and drop env,
# rename and the rollout callback unless this project has its simulator; the model's action chunk and sizes
# below are ACT's on ALOHA (50 Hz). Datasets written by `python -m mtil export-lerobot` record their simulator
# themselves (conf/memory_lerobot.yaml).
seed_everything: 0
trainer:
  max_epochs: 500
  check_val_every_n_epoch: 5
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: lerobot
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 100
        episodes: 50
checkpoint:
  root_dir: checkpoints/lerobot
data:
  class_path: datamodules.lerobot.LeRobotDataModule
  init_args:
    root: data/lerobot/aloha_sim_insertion_human  # fill in: a local LeRobot dataset folder
    obs_keys: [observation.state, observation.images.top]
    rename: {observation.state: qpos, observation.images.top: top}
    env:
      class_path: datamodules.act.ACTDataModule
      init_args: {task: sim_insertion, cameras: [top], image_size: [240, 320]}
    image_size: [240, 320]
    stats: recompute  # the training split's statistics (dataset: the dataset's own meta/stats.json)
    frame_cache: data/lerobot/frame_cache/aloha_sim_insertion_human  # each video decoded once
    batch_size: 8
    num_workers: 2
model:
  chunk_size: 100
  history: full
  backbone:
    kind: mamba2
    d_model: 512
    n_layers: 4
    d_state: 64
    headdim: 64
  encoder:
    image_backbone: resnet18
    pretrained: true
    image_features: 512
    frame_chunk: 16  # frames per ResNet-18 pass: at 480x640 a frame holds ~0.15 GB of activations in training (RESULTS §12)
    checkpointing: true
  lr: 1.0e-4
  warmup_steps: 500
