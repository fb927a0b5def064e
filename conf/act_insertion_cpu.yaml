# conf/act_cpu.yaml on sim_insertion (peg into socket, both arms): the 96x128 table region holding both spawn
# boxes of a 240x320 top-camera render with the cheap settings, the small CNN with spatial softmax, crops to
# 88x120, bf16 autocast. Seed 100: 42% of 50 rollouts after 92 min of fit on a 2-core CPU (benchmarks/RESULTS.md
# section 12); the low-dim twin (conf/act_insertion_lowdim.yaml) needed batch 4 and 400 epochs for its 87%.
# python -m mtil fit --config conf/act_insertion_cpu.yaml
base: act_cpu.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_insertion_cpu
checkpoint:
  root_dir: checkpoints/act_sim_insertion_cpu
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_insertion_roi96x128
    gen_roi: [92, 96, 96, 128]  # the table around both spawn boxes (socket left, peg right), from a 240x320 render
    task: sim_insertion
