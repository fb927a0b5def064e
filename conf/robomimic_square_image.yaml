# conf/robomimic_square.yaml with the agentview and eye-in-hand cameras (84x84) + proprioception, as Robomimic's
# image datasets (for a downloaded file: square/ph/image_v15.hdf5); the small CNN trains on a CPU, slowly.
base: [robomimic_square.yaml, robomimic_lift_image.yaml]
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: robomimic_square_image  # apart from the low-dim runs
checkpoint:
  root_dir: checkpoints/robomimic_square_image
data:
  class_path: datamodules.robomimic.RobomimicDataModule
  init_args:
    path: data/robomimic/square/image.hdf5
    generate_task: NutAssemblySquare
