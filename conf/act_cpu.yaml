# conf/act.yaml sized for a CPU: ACT's sim_transfer_cube from the top camera (+ qpos), frames generated and
# rendered at 96x128 with the cheap render settings (no shadows or multisampling, in generation and rollouts
# alike), a small CNN with spatial softmax from scratch, random crops to 88x120, bf16 autocast (the fastest CPU
# setting in benchmarks/encoder_throughput.py). NOT yet a working recipe (issue vision-cpu, RESULTS §12): trained
# here for 120 epochs (720 steps, 7743 s on 2 threads) it reached val/loss 0.0154, still falling, and 0% success:
# at 96x128 the cube is 12 pixels of the frame. Generation of the 50 episodes: about 6 min.
# python -m mtil fit --config conf/act_cpu.yaml
base: act.yaml
trainer:
  max_epochs: 120
  check_val_every_n_epoch: 10
  precision: bf16-mixed
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_transfer_cube_cpu
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 40
        episodes: 10
checkpoint:
  root_dir: checkpoints/act_sim_transfer_cube_cpu
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_transfer_cube_96x128
    gen_height: 96
    gen_width: 128
    fast_render: true
    num_workers: 0
model:
  backbone:
    d_model: 128
    n_layers: 4
    d_state: 32
    headdim: 32
  encoder:
    image_backbone: small_cnn
    pretrained: false
    pool: spatial_softmax
    crop: [88, 120]
    image_features: 64
    frame_chunk: 512
    checkpointing: false
    lowdim_hidden: 128
  lr: 3.0e-4
  warmup_steps: 200
