# conf/robomimic_lift.yaml with the agentview and eye-in-hand cameras (84x84) + proprioception, as Robomimic's
# image datasets (for a downloaded file: lift/ph/image_v15.hdf5), sized to train on a CPU: robomimic's visual
# core in small (the project's small CNN with spatial softmax, one per camera, from scratch), random 76x76 crops
# in training (centre crops in rollouts), bf16 autocast (the fastest CPU setting in
# benchmarks/encoder_throughput.py), 50 epochs. Measured on the 2-core development CPU: benchmarks/RESULTS.md §12.
# python -m mtil fit --config conf/robomimic_lift_image.yaml
base: robomimic_lift.yaml
trainer:
  max_epochs: 50
  check_val_every_n_epoch: 5
  precision: bf16-mixed
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: robomimic_lift_image  # apart from the low-dim runs
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 25
        episodes: 50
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
    pool: spatial_softmax
    crop: [76, 76]
    image_features: 64
    share_image_encoder: false
