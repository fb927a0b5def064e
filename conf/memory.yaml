# MTIL (full history) on the `cue` memory task: the cue is visible for 3 steps, then 20 identical steps of delay
# (longer than the 10-step window of the ablation), then the agent must reach the cued target.
# python -m mtil fit --config conf/memory.yaml
seed_everything: 0
trainer:
  max_epochs: 80
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: memory_cue
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 10
        episodes: 50
checkpoint:
  root_dir: checkpoints/memory_cue
data:
  class_path: datamodules.memory.MemoryDataModule
  init_args:
    data_dir: data/memory_cue
    task: cue
    delay: 20
    num_episodes: 200
    batch_size: 16
model:
  chunk_size: 8
  history: full
  backbone:
    kind: mamba2
    d_model: 64
    n_layers: 2
    d_state: 16
    headdim: 16
    block_len: 32  # SSD block length (the scan's chunk; not the action chunk K above)
  encoder:
    lowdim_hidden: 64
  lr: 0.002
  warmup_steps: 20
