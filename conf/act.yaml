# MTIL (full history) on ACT's sim_transfer_cube: bimanual ALOHA in MuJoCo, images (top camera) + qpos,
# the paper's setup. Generates 50 scripted demonstrations on first use (about 10 s each at 480x640 on a CPU).
# Training on images is GPU work: see benchmarks/RESULTS.md for the cost. Peak memory with these settings (batch
# 8 x 400 frames, 2 workers, 16 frames per ResNet-18 pass): 13.3 GB expected on a CPU (RESULTS §12).
# python -m mtil fit --config conf/act.yaml
seed_everything: 0
trainer:
  max_epochs: 500
  check_val_every_n_epoch: 5
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_transfer_cube
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 100  # training epochs (rollouts run at the end of a validation epoch)
        episodes: 50
checkpoint:
  root_dir: checkpoints/act_sim_transfer_cube
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_transfer_cube
    task: sim_transfer_cube
    obs_mode: images
    cameras: [top]
    num_episodes: 50
    batch_size: 8
    num_workers: 2
model:
  chunk_size: 100  # ACT's chunk on ALOHA
  history: full
  backbone:
    kind: mamba2
    d_model: 512
    n_layers: 4
    d_state: 64
    headdim: 64
  encoder:
    image_backbone: resnet18
    pretrained: true  # ImageNet weights through timm (cached after the first download)
    image_features: 512
    frame_chunk: 16  # frames per ResNet-18 pass: at 480x640 a frame holds ~0.15 GB of activations in training (RESULTS §12)
    checkpointing: true
  lr: 1.0e-4
  warmup_steps: 500
