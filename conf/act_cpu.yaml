# conf/act.yaml sized for a CPU: ACT's sim_transfer_cube from the top camera (+ qpos). The camera renders at
# 240x320 with the cheap settings (no shadows or multisampling, in generation and rollouts alike) and the policy
# sees its 96x128 table region around the cube's spawn box (data.gen_roi): the cube covers ~80 pixels there, 12
# in a whole 96x128 frame. A small CNN with spatial softmax from scratch, random crops to 88x120, bf16 autocast
# (the fastest CPU setting in benchmarks/encoder_throughput.py), 140 epochs at lr 5e-4. Why the region: whole
# 96x128 frames trained 120 epochs to 0% (RESULTS §12), and benchmarks/cube_localisation.py finds the cube to
# 0.2 cm in the region and not at all (7.9 cm, the spread of its positions) in the whole frame. Trained here
# (seed 100, 2 threads): 100% of 50 rollouts after 1 h 42 min of fit (+ ~6 min generating the 50 episodes);
# 3.8 GB peak (RESULTS §12). 100 epochs at lr 3e-4 gave 74%.
# python -m mtil fit --config conf/act_cpu.yaml
base: act.yaml
trainer:
  max_epochs: 140
  check_val_every_n_epoch: 10
  precision: bf16-mixed
  logger:
    class_path: mtil.tracking.MTILMLFlowLogger
    init_args:
      experiment_name: act_sim_transfer_cube_cpu
  callbacks:
    - class_path: callbacks.rollout.RolloutCallback
      init_args:
        every_n_epochs: 70
        episodes: 10
checkpoint:
  root_dir: checkpoints/act_sim_transfer_cube_cpu
data:
  class_path: datamodules.act.ACTDataModule
  init_args:
    data_dir: data/act/sim_transfer_cube_roi96x128
    gen_height: 240
    gen_width: 320
    gen_roi: [92, 116, 96, 128]  # the table around the cube's spawn box, from a 240x320 render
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
  lr: 5.0e-4
  warmup_steps: 100
