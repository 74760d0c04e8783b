# The trained encoder against the training-free code of the same neurons (README, "The shipped
# encoder E"). Run from the repository root:
#   vdna-pr-bench config/bench_encoder.yaml
# vdna-pr rows use the shipped E (encoders/); a W row needs W, which is not shipped: export it
# with vdna-pr-train ... --export runs/encoder_with_w.pt --export-head.
# Both sides: the node's defaults (500 bins, L = 5, single window, no normalisation), ranges
# calibrated on each map traverse (E's per-domain policy). Nordland: its validation part only.
shared: ../shared
cache_dir: runs/bench/cache
out_dir: runs/bench_encoder
top_k: 20
# Ground truth of windows: 'last' (newest frames within the tolerance). Under 'any' (any frame
# pair of the two windows) every Gardens Point row is 100 % and the comparison says nothing.
window_rule: last
backbone:
  kind: onnx
  weights: '{shared}/models/mobilenet_v2_1.0_224.onnx'
  batch_size: 16
vdna:
  bins: 500
  seq_len: 5
datasets:
  - name: Gardens Point
    map: '{shared}/data/gardens_point/day_right'
    query: '{shared}/data/gardens_point/day_left'
    tolerance: 2
  - name: Nordland
    map: '{shared}/data/nordland_64x32/summer'
    query: '{shared}/data/nordland_64x32/winter'
    tolerance: 1
    start: 1904
methods:
  - {label: VDNA quantile (all), method: vdna-quantile}
  - {label: VDNA quantile (last layer), method: vdna-quantile, selection: '-1'}
  - {label: VDNA quantile (last 3 layers), method: vdna-quantile, selection: '-3:-1'}
  - {label: VDNA-PR_all, method: vdna-pr}
# More rows (each costs ~5 min on Gardens Point, ~12 min on Nordland on this loaded machine):
#   - {label: VDNA-PR (last 3 layers), method: vdna-pr, selection: '-3:-1'}
#   - {label: VDNA-PR_W, method: vdna-pr-w}   # with --checkpoint vdna-pr-w=<E with W>
