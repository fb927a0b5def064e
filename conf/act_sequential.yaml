# MTIL (full history) on the paper's sequential insertion (mtil/envs/aloha_sequential.py): the left arm hands a
# peg to the right one, which inserts it into socket A, returns to the same ready pose, then into socket B.
# Images (top camera) + qpos; 50 scripted demonstrations of 700 steps generated on first use.
# python -m mtil fit --config conf/act_sequential.yaml
base: act.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_sequential_insertion
checkpoint:
  root_dir: checkpoints/act_sim_sequential_insertion
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_sequential_insertion
    task: sim_sequential_insertion
