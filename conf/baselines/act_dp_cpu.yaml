# Diffusion Policy on sim_transfer_cube from the top camera, the CPU image setting of conf/act_cpu.yaml (the
# 96x128 table region of a 240x320 render, cheap rendering, bf16 autocast) at DP's CPU size (down_dims
# [64, 128, 256], DDIM 10 steps, as act_lowdim_dp_cpu.yaml); the small CNN from scratch through a spatial
# softmax (32 keypoints -> 64 features; DP's visual core, ResNet-18 in the paper); 64 windows per batch (DP's
# image batch). A step of 64 windows (benchmarks/baseline_step_cost.py): 1.6 s fp32 on one thread of a 2-core
# AVX-512 Xeon without AMX (another fit beside it; 3.0 s with the kept bf16 autocast there: add
# `--trainer.precision 32-true`), 4 h for 30 epochs of 313 steps; 0.31 s fp32, 0.24 s bf16 on two threads of an
# AVX-512 EPYC with avx512_bf16, ~40 min of steps for 30 epochs (seed 300 fitted alone in 59 min with
# validation; seeds 100/200/300: 60 / 86 / 80% success, RESULTS §9).
# python -m mtil fit --config conf/baselines/act_dp_cpu.yaml
base: ../act_cpu.yaml
trainer:
  check_val_every_n_epoch: 1  # a val/loss every epoch: the kept checkpoint is the minimum
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 0  # 50 rollouts at the end of the fit; python -m mtil evaluate for the kept checkpoint
        episodes: 50
  max_epochs: 30
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: sim_transfer_cube_dp_cpu
checkpoint:
  root_dir: checkpoints/sim_transfer_cube_dp_cpu
model:
  class_path: mtil.baselines.diffusion.DiffusionModule
  init_args:
    obs_steps: 2
    horizon: 16
    n_action_steps: 8
    down_dims: [64, 128, 256]
    step_dim: 64
    train_steps: 100
    scheduler: ddim
    inference_steps: 10
    image_backbone: small_cnn
    pretrained: false
    norm: group
    image_features: 64
    windows_per_batch: 64
    # every optimiser argument is given: a class_path switch keeps the base's values of same-named arguments
    lr: 1.0e-3
    weight_decay: 1.0e-6
    betas: [0.95, 0.999]
    warmup_steps: 200
    min_lr_ratio: 0.0
