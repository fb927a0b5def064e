# Diffusion Policy on sim_insertion from the top camera, the CPU image setting of conf/act_insertion_cpu.yaml
# (the 96x128 region around both spawn boxes); sizes as act_dp_cpu.yaml.
# python -m mtil fit --config conf/baselines/act_insertion_dp_cpu.yaml
base: [../act_insertion_cpu.yaml, act_dp_cpu.yaml]
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: sim_insertion_dp_cpu
checkpoint:
  root_dir: checkpoints/sim_insertion_dp_cpu
