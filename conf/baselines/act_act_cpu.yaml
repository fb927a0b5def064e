# ACT on sim_transfer_cube from the top camera, the CPU image setting of conf/act_cpu.yaml (the 96x128 table
# region of a 240x320 render, cheap rendering, bf16 autocast) at ACT's CPU size (hidden 128, ff 512, 2 encoder +
# 1 decoder layers, 2 CVAE layers, batch 64, as act_lowdim_act_cpu.yaml); the small CNN from scratch, its
# 12x16 feature map as 192 image tokens with 2-D sine positions (ACT's design, ResNet-18's map in the paper).
# What a step costs (benchmarks/baseline_step_cost.py, 64 windows): 6.5 s fp32 on one thread of a 2-core
# AVX-512 Xeon without AMX (another fit beside it; 8.7 s with bf16 there: add `--trainer.precision 32-true`),
# 11 h for 20 epochs of 313 steps; 1.42 s fp32 and 1.07 s with the kept bf16 autocast on two threads of an
# AVX-512 EPYC with avx512_bf16, ~1.9 h for 20 (RESULTS §9). Dropout's random numbers take 27% of a step
# (CPU RNG, mostly on the attention weights of 193 tokens).
# python -m mtil fit --config conf/baselines/act_act_cpu.yaml
base: ../act_cpu.yaml
trainer:
  check_val_every_n_epoch: 1  # a val/loss every epoch: the kept checkpoint is the minimum
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 0  # 50 rollouts at the end of the fit; python -m mtil evaluate for the kept checkpoint
        episodes: 50
  max_epochs: 20
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: sim_transfer_cube_act_cpu
checkpoint:
  root_dir: checkpoints/sim_transfer_cube_act_cpu
model:
  class_path: mtil.baselines.act.ACTModule
  init_args:
    chunk_size: 100
    hidden: 128
    ff: 512
    heads: 4
    enc_layers: 2
    dec_layers: 1
    vae_layers: 2
    latent_dim: 32
    dropout: 0.1
    kl_weight: 10.0
    proprio_keys: [qpos]
    windows_per_batch: 64
    image_backbone: small_cnn
    pretrained: false
    norm: group
    # every optimiser argument is given: a class_path switch keeps the base's values of same-named arguments
    lr: 3.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.999]
    warmup_steps: 200
    min_lr_ratio: 0.1
