# MTIL (full history) on the `sequence` memory task: visit targets 0, 1, 2 in order, returning home between them;
# at home the observation is the same whatever has been done, for 12 steps (more than the 10-step window).
# Combine with an ablation file to compare, e.g.
# python -m mtil fit --config conf/memory_window10.yaml --config conf/memory_sequence.yaml
base: memory.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: memory_sequence
checkpoint:
  root_dir: checkpoints/memory_sequence
data:
  class_path: datamodules.memory.MemoryDataModule
  init_args:
    data_dir: data/memory_sequence_dwell12
    task: sequence
    dwell: 12  # longer than the 10-step window: at home, 12 identical observations (see benchmarks/RESULTS.md)
