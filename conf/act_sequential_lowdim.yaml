# conf/act_sequential.yaml with low-dimensional observations (qpos + the peg's pose): trains on a CPU.
# python -m mtil fit --config conf/act_sequential_lowdim.yaml
base: [act_sequential.yaml, act_lowdim.yaml]
checkpoint:
  root_dir: checkpoints/act_sim_sequential_insertion_lowdim
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_sequential_insertion_lowdim
    task: sim_sequential_insertion
