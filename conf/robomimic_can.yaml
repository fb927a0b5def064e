# conf/robomimic_lift.yaml on PickPlaceCan.
base: robomimic_lift.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: robomimic_can
checkpoint:
  root_dir: checkpoints/robomimic_can
data:
  class_path: datamodules.robomimic.RobomimicDataModule
  init_args:
    path: data/robomimic/can/low_dim.hdf5
    generate_task: PickPlaceCan
