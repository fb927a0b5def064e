# conf/act_sequential.yaml sized for a CPU, as conf/act_cpu.yaml is for the transfer cube: the top camera rendered
# at 240x320 with the cheap settings, of which the policy sees the 96x128 region at row 92, column 80 (the peg's
# start area, the handover and both sockets; socket A is the lower one in the image), the small CNN with spatial
# softmax from scratch, random crops to 88x120, bf16 autocast. 300 epochs, as the low-dim twin
# (conf/act_sequential_lowdim.yaml) needs. What it costs (benchmarks/RESULTS.md section 10): at act_cpu.yaml's cost
# per frame on a CPU with AMX, ~6.4 h at two threads; on a 2-core AMD EPYC without AVX-512 (one thread, beside two
# other fits) bf16 autocast took 389 s per step and fp32 (--trainer.precision 32-true, which a fit's first lines
# suggest there) 74 s: 6 steps an epoch, ~37 h for 300; on a 2-core AMD EPYC with AVX-512 bf16 instructions (two
# threads) bf16 is 2.6x faster than fp32, ~7.5 h for 300. GPU work in practice; resume with --ckpt_path last.
# python -m mtil fit --config conf/act_sequential_cpu.yaml
base: act_cpu.yaml
trainer:
  max_epochs: 300
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_sequential_insertion_cpu
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 100
        episodes: 10
checkpoint:
  root_dir: checkpoints/act_sim_sequential_insertion_cpu
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_sequential_insertion_roi96x128
    gen_roi: [92, 80, 96, 128]  # the table from the peg's start area to both sockets, from a 240x320 render
    task: sim_sequential_insertion
