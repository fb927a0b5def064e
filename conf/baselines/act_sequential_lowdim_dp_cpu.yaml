# Diffusion Policy on sim_sequential_insertion, low-dim, CPU size (down_dims [64, 128, 256], DDIM 10 steps).
# python -m mtil fit --config conf/baselines/act_sequential_lowdim_dp_cpu.yaml
base: ../act_sequential_lowdim.yaml
trainer:
  check_val_every_n_epoch: 1  # a val/loss every epoch: the kept checkpoint is the minimum
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 0  # 50 rollouts at the end of the fit; python -m mtil evaluate for the kept checkpoint
        episodes: 50
  # 40 epochs of 122 batches of 256 windows (4.9k steps; the cube's CPU DP: 7k): 5758 s at one thread beside another
  # fit (RESULTS §10); 100 epochs paced at 3.7 h
  max_epochs: 40
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: sim_sequential_insertion_lowdim_dp_cpu
checkpoint:
  root_dir: checkpoints/sim_sequential_insertion_lowdim_dp_cpu
model:
  class_path: mtil.baselines.diffusion.DiffusionModule
  init_args:
    # CPU size (the paper's: down_dims [256, 512, 1024], step embedding 256, 100 DDPM inference steps)
    obs_steps: 2
    horizon: 16
    n_action_steps: 8
    down_dims: [64, 128, 256]
    step_dim: 64
    train_steps: 100
    scheduler: ddim
    inference_steps: 10
    windows_per_batch: 256
    # every optimiser argument is given: a class_path switch keeps the base's values of same-named arguments
    lr: 1.0e-3
    weight_decay: 1.0e-6
    betas: [0.95, 0.999]
    warmup_steps: 200
    min_lr_ratio: 0.0
