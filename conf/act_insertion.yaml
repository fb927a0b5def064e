# conf/act.yaml on sim_insertion (peg into socket, both arms).
base: act.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_insertion
checkpoint:
  root_dir: checkpoints/act_sim_insertion
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_insertion
    task: sim_insertion
