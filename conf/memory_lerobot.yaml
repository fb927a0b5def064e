# conf/memory.yaml trained from the same demonstrations written as a LeRobot dataset. Make it first:
#   python -m mtil export-lerobot --config conf/memory.yaml --out data/lerobot/memory_cue
#   python -m mtil fit --config conf/memory_lerobot.yaml
# Rollouts use the environment of the data module the dataset was exported from (recorded in meta/mtil.json);
# the split is the one recorded in meta/info.json, so the run sees the same training episodes as conf/memory.yaml.
base: memory.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: memory_cue_lerobot
checkpoint:
  root_dir: checkpoints/memory_cue_lerobot
data:
  class_path: datamodules.lerobot.LeRobotDataModule
  init_args:
    root: data/lerobot/memory_cue
    batch_size: 16
