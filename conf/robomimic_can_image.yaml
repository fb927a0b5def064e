# conf/robomimic_can.yaml with the agentview and eye-in-hand cameras (84x84) + proprioception, as Robomimic's
# image datasets (for a downloaded file: can/ph/image_v15.hdf5); the small CNN trains on a CPU, slowly.
base: [robomimic_can.yaml, robomimic_lift_image.yaml]
trainer:
  max_epochs: 70  # 96% of 50 rollouts in 82 min of fit here; 50 (Lift's) gave 84%, under-fitted (RESULTS §12)
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: robomimic_can_image  # apart from the low-dim runs
checkpoint:
  root_dir: checkpoints/robomimic_can_image
data:
  class_path: datamodules.robomimic.RobomimicDataModule
  init_args:
    path: data/robomimic/can/image.hdf5
    generate_task: PickPlaceCan
    generate_fast_render: true  # no shadows or reflections in generation and rollouts: cheaper frames on a CPU (RESULTS §12)
