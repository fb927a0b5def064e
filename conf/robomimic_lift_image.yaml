# conf/robomimic_lift.yaml with the agentview and eye-in-hand cameras (84x84) + proprioception, as Robomimic's
# image datasets; the small CNN trains on a CPU, slowly.
base: robomimic_lift.yaml
trainer:
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: robomimic_lift_image  # apart from the low-dim runs
checkpoint:
  root_dir: checkpoints/robomimic_lift_image
data:
  class_path: datamodules.robomimic.RobomimicDataModule
  init_args:
    path: data/robomimic/lift/image.hdf5
    obs_keys: [robot0_eef_pos, robot0_eef_quat, robot0_gripper_qpos, agentview_image, robot0_eye_in_hand_image]
    generate_images: true
    batch_size: 8
model:
  encoder:
    image_backbone: small_cnn
    image_features: 64
    share_image_encoder: false
