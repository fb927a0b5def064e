# ACT on sim_transfer_cube, low-dim, CPU size (hidden 128, ff 512, 2 encoder + 1 decoder layers, 2 CVAE layers, batch 64).
# python -m mtil fit --config conf/baselines/act_lowdim_act_cpu.yaml
base: ../act_lowdim.yaml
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
      experiment_name: sim_transfer_cube_lowdim_act_cpu
checkpoint:
  root_dir: checkpoints/sim_transfer_cube_lowdim_act_cpu
model:
  class_path: mtil.baselines.act.ACTModule
  init_args:
    # CPU size (the paper's: hidden 512, ff 3200, 8 heads, 4+4 layers, batch 8, lr 1e-5, 10k steps);
    # measured: ~3 min per epoch (281 batches) on the 2-core CPU, shared: about an hour per run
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
    # every optimiser argument is given: a class_path switch keeps the base's values of same-named arguments
    lr: 3.0e-4
    weight_decay: 1.0e-4
    betas: [0.9, 0.999]
    warmup_steps: 200
    min_lr_ratio: 0.1
