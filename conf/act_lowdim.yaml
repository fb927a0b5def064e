# conf/act.yaml with low-dimensional observations (qpos + object pose): trains on a CPU.
base: act.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_transfer_cube_lowdim  # apart from the image runs
  max_epochs: 100  # transfer cube: 90-100% rollout success from epoch 50 on (benchmarks/RESULTS.md)
  check_val_every_n_epoch: 10
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 50
        episodes: 50
checkpoint:
  root_dir: checkpoints/act_sim_transfer_cube_lowdim
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_transfer_cube_lowdim
    obs_mode: lowdim
    num_workers: 0
model:
  backbone:
    d_model: 128
    n_layers: 4
    d_state: 32
    headdim: 32
  encoder:
    lowdim_hidden: 128
  lr: 1.0e-3
  warmup_steps: 100
