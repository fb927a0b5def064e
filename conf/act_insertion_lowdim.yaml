# conf/act_lowdim.yaml on sim_insertion, with 4 trajectories per batch and 400 epochs: 4x the optimizer steps of
# batch 8 and 200 epochs moved rollout success from 76-80% to 86-90% (benchmarks/RESULTS.md §15b).
base: [act_insertion.yaml, act_lowdim.yaml]
trainer:
  max_epochs: 400
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 100
        episodes: 50
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_insertion_lowdim
checkpoint:
  root_dir: checkpoints/act_sim_insertion_lowdim
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_insertion_lowdim
    task: sim_insertion
    batch_size: 4
