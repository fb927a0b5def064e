# Diffusion Policy on sim_sequential_insertion from the top camera, the CPU image setting of
# conf/act_sequential_cpu.yaml (the 96x128 region holding the peg's start area, the handover and both sockets);
# sizes as act_dp_cpu.yaml.
# python -m mtil fit --config conf/baselines/act_sequential_dp_cpu.yaml
base: [../act_sequential_cpu.yaml, act_dp_cpu.yaml]
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: sim_sequential_insertion_dp_cpu
checkpoint:
  root_dir: checkpoints/sim_sequential_insertion_dp_cpu
