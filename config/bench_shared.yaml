# vdna-pr-bench on the shared data with the shared MobileNetV2 (run from the repository root):
#   vdna-pr-bench config/bench_shared.yaml
# Trained methods need their checkpoint (and, for VDNA-PR, the calibration it was trained with):
#   vdna-pr-bench config/bench_shared.yaml --checkpoint vdna-pr=runs/train/encoder.pt \
#       --checkpoint vdna-pr-w=runs/train/encoder.pt --calibration runs/train/calibration.pt
# {shared} is ../shared unless --shared or the environment variable VDNA_PR_SHARED says otherwise.
shared: ../shared
cache_dir: runs/bench/cache
out_dir: runs/bench
top_k: 20
# Ground truth of windows: 'last' compares the newest frames of a map and a query window (the
# rule this table has always been made under); 'any' (vdna-pr-eval's default) counts any frame
# pair, which on Gardens Point at L = 5 and +-2 frames puts most rows at 100 %.
window_rule: last
backbone:
  kind: onnx
  weights: '{shared}/models/mobilenet_v2_1.0_224.onnx'
  batch_size: 16
vdna:
  bins: 500
  seq_len: 5
# Used only to train SeqVLAD_frozen (when its checkpoint is missing): the project's mining
# schedule, shortened to fit a CPU (about 15 minutes on 2 cores).
train:
  epochs: 3
  triplets_per_epoch: 1000
  cache_negatives: 2000
  max_minutes: 25
datasets:
  - name: Gardens Point
    map: '{shared}/data/gardens_point/day_right'
    query: '{shared}/data/gardens_point/day_left'
    tolerance: 2
  # The validation part of Nordland (frames after images-19040.png, 480 per season): the
  # training part is the training domain of the trained methods, and it keeps the run short.
  - name: Nordland
    map: '{shared}/data/nordland_64x32/summer'
    query: '{shared}/data/nordland_64x32/winter'
    tolerance: 1
    start: 1904
methods:
  - {label: GAP (single frame), method: gap, selection: '-1', map_len: 1, query_len: 1}
  - {label: GAP (sequence mean), method: gap, selection: '-1'}
  - {label: SeqSLAM, method: seqslam}
  - {label: SeqVLAD_calib, method: seqvlad-calib, selection: '-1'}
  - label: SeqVLAD_frozen
    method: seqvlad-frozen
    selection: '-1'
    checkpoint: runs/bench/seqvlad_frozen.pt
    # trained on the Nordland training part when the checkpoint does not exist yet
    train: {map: '{shared}/data/nordland_64x32/summer',
            query: '{shared}/data/nordland_64x32/winter', stop: 1904}
  - {label: VDNA exact EMD (all), method: vdna-emd, max_places: 250}
  - {label: VDNA quantile (all), method: vdna-quantile}
  - {label: VDNA quantile (last layer), method: vdna-quantile, selection: '-1'}
  - {label: VDNA quantile (last 3 layers), method: vdna-quantile, selection: '-3:-1'}
  - {label: VDNA-PR_all, method: vdna-pr}
  - {label: VDNA-PR_W, method: vdna-pr-w}
  - {label: VDNA-PR (last 3 layers), method: vdna-pr, selection: '-3:-1'}
  # the node's whole pipeline: normalisation + sequence matching + acceptance, then geometric
  # verification (Nordland's 64x32 frames are not verifiable: its verified column is 0)
  - {label: VDNA quantile (all) + node pipeline, method: vdna-quantile, pipeline: verified}
  - {label: VDNA-PR_all + node pipeline, method: vdna-pr, pipeline: verified}
sequence_study:
  methods: [GAP (sequence mean), SeqSLAM, SeqVLAD_calib, VDNA quantile (all), VDNA-PR_all]
  lengths: [[1, 5], [5, 1], [5, 5], [15, 15], [25, 25]]
layer_study:
  methods: [vdna-quantile, vdna-pr]
