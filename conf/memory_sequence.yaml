# MTIL (full history) on the `sequence` memory task: visit targets 0, 1, 2 in order, returning home between them;
# at home the observation is the same whatever has been done. Combine with an ablation file to compare, e.g.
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
    data_dir: data/memory_sequence
    task: sequence
