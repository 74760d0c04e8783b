# The node's pipeline rows of config/bench_shared.yaml alone (minutes instead of an hour):
#   vdna-pr-bench config/bench_pipeline.yaml --no-studies
# Each method once plain (ranking only), once with the matching stage (normalisation, sequence
# matching, acceptance: recall at 100 % precision), for all neurons also with normalisation
# alone (single windows, sequence_length 1) and once with geometric verification too (recall at 100 % precision by the node's rule); the quantile code and the
# shipped encoder E on the same neuron selections. Nordland's 64x32 frames are not verifiable.
shared: ../shared
cache_dir: runs/bench/cache
out_dir: runs/bench_pipeline
top_k: 20
# Ground truth of windows: 'any' (vdna-pr-eval's default: any frame pair of the two windows
# within the tolerance), as the node's pipeline is scored elsewhere; 'last' compares only the
# newest frames (config/bench_shared.yaml's rule).
window_rule: any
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
  - {label: VDNA quantile (all) + normalisation, method: vdna-quantile, pipeline: normalised}
  - {label: VDNA quantile (all) + matching, method: vdna-quantile, pipeline: matched}
  - {label: VDNA quantile (all) + matching + verification, method: vdna-quantile,
     pipeline: verified}
  - {label: VDNA-PR_all, method: vdna-pr}
  - {label: VDNA-PR_all + normalisation, method: vdna-pr, pipeline: normalised}
  - {label: VDNA-PR_all + matching, method: vdna-pr, pipeline: matched}
  - {label: VDNA-PR_all + matching + verification, method: vdna-pr, pipeline: verified}
  - {label: VDNA quantile (last layer), method: vdna-quantile, selection: '-1'}
  - {label: VDNA quantile (last layer) + matching, method: vdna-quantile, selection: '-1',
     pipeline: matched}
  - {label: VDNA-PR (last layer), method: vdna-pr, selection: '-1'}
  - {label: VDNA-PR (last layer) + matching, method: vdna-pr, selection: '-1',
     pipeline: matched}
  - {label: VDNA quantile (last 3 layers), method: vdna-quantile, selection: '-3:-1'}
  - {label: VDNA quantile (last 3 layers) + matching, method: vdna-quantile, selection: '-3:-1',
     pipeline: matched}
  - {label: VDNA-PR (last 3 layers), method: vdna-pr, selection: '-3:-1'}
  - {label: VDNA-PR (last 3 layers) + matching, method: vdna-pr, selection: '-3:-1',
     pipeline: matched}
  - {label: VDNA-PR_W, method: vdna-pr-w}
