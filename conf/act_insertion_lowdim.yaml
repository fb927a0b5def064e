# conf/act_lowdim.yaml on sim_insertion.
base: [act_insertion.yaml, act_lowdim.yaml]
trainer:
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
