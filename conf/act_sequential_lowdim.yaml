# conf/act_sequential.yaml with low-dimensional observations (qpos + the peg's pose): trains on a CPU.
# python -m mtil fit --config conf/act_sequential_lowdim.yaml
base: [act_sequential.yaml, act_lowdim.yaml]
trainer:
  max_epochs: 300  # 700-step episodes and a decision that needs the history: val/loss still falls at epoch 100
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_sequential_insertion_lowdim
checkpoint:
  root_dir: checkpoints/act_sim_sequential_insertion_lowdim
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_sequential_insertion_lowdim
    task: sim_sequential_insertion
