# Train the VDNA-PR neuron encoder E on Nordland (summer vs winter, same filename = same place)
# with the shared MobileNetV2, on a 2-core CPU in under 30 minutes:
#   vdna-pr-train --config config/train_nordland.yaml --save runs/encoder_nordland_mnv2.pt
# Paths are relative to the repository root. Never train or tune on Gardens Point (test set).
backbone:
  kind: onnx
  weights: ../shared/models/mobilenet_v2_1.0_224.onnx
  layers: []            # default: the last 11 ReLU6 layers, 9344 neurons
  batch_size: 16
vdna:
  bins: 100             # paper: 500; 100 keeps the Nordland caches at 4.4 GB (see README)
  seq_len: 5
  range_scale: 1.2
  calibration: runs/calib_nordland_mnv2_b100.pt   # made on the training frames if missing
encoder:
  code_dim: 4
  head_dim: 128
train:
  traverses:
    - ../shared/data/nordland_64x32/summer
    - ../shared/data/nordland_64x32/winter
  split_after: images-19040.png
  gt: frames
  pos_frames: 1
  neg_frames: 10
  cache_dir: runs/cache
  calibration_every: 8
  out_dir: runs/train_nordland
  epochs: 3
  triplets_per_epoch: 1000
  pretrain_steps: 200   # EMD-geometry warm start of E (see vdna_pr_ros/training/trainer.py)
  pretrain_pairs: 16
  lr: 0.001
  weight_decay: 0.01
  margin: 0.1
  seed: 0
  cache_queries: 1000
  cache_negatives: 5000
  keep_hardest: 500
  refresh_every: 1500
  positives_per_triplet: 1
  negatives_per_triplet: 5
  negatives_from_top: 0   # 0 = the hardest (paper)
  scale_invariant: true   # without it the hard triplets collapse every code (see README)
  batch_triplets: 8
  neurons_per_step: 128
  mining_neurons: 256
  val_neurons: 1024
  loss_on: head
  select_by: codes
  max_minutes: 25
