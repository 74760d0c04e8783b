# Parameters of vpr_node (vdna_pr_ros). Generated from vdna_pr_ros/config.py by
#   python -m vdna_pr_ros.config_yaml > config/vpr_node.yaml
# Load with
#   ros2 run vdna_pr_ros vpr_node --ros-args --params-file config/vpr_node.yaml
# [ro] = read-only: set it at start-up, a change needs a restart.
/**:
  ros__parameters:
    node:
      # Camera topic to subscribe to. [ro]
      image_topic: '/camera/image_raw'
      # raw (sensor_msgs/Image) or compressed (sensor_msgs/CompressedImage). One of: raw,
      # compressed. [ro]
      image_transport: 'raw'
      # best_available (reliable with reliable publishers, so large raw frames arrive; best
      # effort once a best-effort camera appears), sensor_data (best effort) or reliable.
      # One of: best_available, sensor_data, reliable. [ro]
      qos: 'best_available'
      # Prebuilt map from vdna-pr-map (empty: start with an empty map; needs online true).
      # [ro]
      map_path: ''
      # frame_id of map poses (~/candidate_poses, ~/markers, map_frame_id of the messages).
      map_frame: 'map'
      # Candidates published per query. Range [1, 1000].
      top_k: 5
      # Also require the best candidate's single-window distance (normalised space) to be at
      # most this before accepting it (0 = no distance gate; see the matching section).
      # Range [0, 1e+09].
      accept_distance: 0.0
      # Seconds: frames closer than this to the last one used are skipped (0 = use all).
      # Range [0, 3600].
      min_stamp_gap: 0.0
      # Seconds: a larger stamp gap between frames restarts the window (0 = never). Range
      # [0, 3600].
      max_frame_gap: 2.0
      # Online loop closure: add the node's own windows to the map while driving.
      online: false
      # Online: add every N-th window. Range [1, 1e+06].
      add_every: 1
      # Online: add a window once the robot moved this far (metres, needs odom_topic; 0 =
      # off). Range [0, 1e+06].
      add_every_metres: 0.0
      # nav_msgs/Odometry topic giving poses for entries added online (empty = none). [ro]
      odom_topic: ''
      # Online: entries added less than this many seconds before the query are not searched.
      # Range [0, 1e+09].
      exclude_recent_s: 30.0
      # Online: the newest N entries added online are not searched. Range [0, 1e+09].
      exclude_recent_entries: 0
      # Map file written at shutdown and by ~/save_map (empty: no save at shutdown, and
      # ~/save_map writes map_path).
      save_map_on_shutdown: ''
      # Let saves replace a file that holds another map (else refused; at shutdown the map
      # goes to a timestamped file beside it instead).
      overwrite_map: false
      # Publish ~/match_image (query and best match side by side).
      publish_match_image: false
      # Deprecated, removed in the next version: also publish the candidates JSON document
      # (std_msgs/String, vdna_pr_ros/ros/candidates.py) on ~/candidates_json.
      publish_json: false
      # Seconds between /diagnostics messages. Range [0.01, 3600].
      diagnostics_period: 1.0
      # Frames per second the camera publishes (0 = unknown: estimated from the stamps).
      # Lost frames are counted from stamp gaps against it, and /diagnostics warns when
      # frames arrive at below 90 % of it. Range [0, 10000].
      expected_rate_hz: 0.0
      # Largest accepted image (width x height); bigger messages are rejected as 'huge'.
      # Range [1, 1e+09].
      max_image_pixels: 50000000
      # Map search (node and vdna-pr-eval --map): flat (exact), approx (IVF shortlist +
      # exact re-ranking) or auto. One of: auto, flat, approx. [ro]
      index: 'auto'
      # With index auto: entries from which the approximate index is used (trained once).
      # Range [2, 1e+09]. [ro]
      index_approx_above: 5000
      # vdna-quantile: keep the window as per-activation bin indices with incremental sums
      # (bit-identical descriptors, several times less work per frame); false: the reference
      # dense-count window. Other methods always use the reference window. [ro]
      incremental_window: true
      # Worker threads per frame: 2 runs the backbone of the next frame beside the window,
      # search and publishing of this one (stamp order kept), and backbone.threads 0 then
      # means all CPUs but one; 1: one thread does everything. Range [1, 2]. [ro]
      pipeline_threads: 2
      # Shared map store for online entries: '' = the node's own map (map_path + online
      # entries in memory, as before); 'milvus:fleet.db' (embedded),
      # 'milvus:http://HOST:19530' (server shared by robots), or 'file:map.pt'. Searched
      # beside the prebuilt map. [ro]
      map_store: ''
      # Robot name stored with this node's entries ('' = the node's namespace and name).
      # [ro]
      robot_id: ''
      # Session name stored with this node's entries ('' = robot_id + the start time). [ro]
      session_id: ''
      # With map_store: search only other robots' entries (else also this robot's older
      # ones).
      store_other_robots_only: false
    backbone:
      # onnx (any ONNX graph), dinov2 (HF dir / hub id or official .pth), tiny-random. One
      # of: dinov2, onnx, tiny-random. [ro]
      kind: 'onnx'
      # .onnx file, HF-format directory or hub id, or a facebookresearch .pth checkpoint.
      # [ro]
      weights: ''
      # DINOv2 size: vits14, vitb14, vitl14, vitg14 (ignored by other kinds). One of:
      # vits14, vitb14, vitl14, vitg14. [ro]
      arch: 'vitb14'
      # Layer names to read; empty means the backbone's default list. [ro]
      layers: []
      # Square input side in pixels (DINOv2: a multiple of 14). Range [8, 4096]. [ro]
      image_size: 224
      # Images per forward pass. Range [1, 1024]. [ro]
      batch_size: 8
      # CPU threads for the backbone (0 = library default). Range [0, 1024]. [ro]
      threads: 0
    vdna:
      # Histogram bins per neuron (paper: 500). Range [2, 100000]. [ro]
      bins: 500
      # Frames per window (paper: L = 5). Range [1, 10000]. [ro]
      seq_len: 5
      # Calibration range expansion around the measured [min, max] (VDNA convention: 1.2).
      # Range [1, 100]. [ro]
      range_scale: 1.2
      # Calibration artefact path (empty: calibrate on the fly where a tool allows it). [ro]
      calibration: ''
    descriptor:
      # Method name, e.g. vdna-pr, vdna-quantile; see vdna_pr_ros.methods. Default
      # vdna-quantile: with the default matching pipeline it ties the shipped E on the
      # Nordland validation part (R@1 54.0 vs 53.8) at under half E's encoding cost
      # (README). [ro]
      method: 'vdna-quantile'
      # Encoder checkpoint for vdna-pr methods; empty: the shipped encoder (encoders/), or
      # vdna-quantile (logged) when it does not fit the backbone and layers. [ro]
      checkpoint: ''
      # Neuron selection: all, a layer index 12, a range 9:12, or layer names. [ro]
      selection: 'all'
      # Quantiles per neuron for the training-free quantile encoder. Range [1, 10000]. [ro]
      quantiles: 4
    matching:
      # Domain normalisation before search: none, center, standardise or whiten:<d>. [ro]
      normalisation: 'standardise'
      # Query statistics: causal (running estimate, the node's) or batch (whole traverse,
      # studies only). One of: causal. [ro]
      query_stats: 'causal'
      # Pseudo-count of the map statistics that warm-start the running query estimate
      # (windows). Range [0, 1e+06]. [ro]
      warmup: 20
      # Effective memory of the running estimate in windows (0 = all windows since the
      # start). Range [0, 1e+09]. [ro]
      memory: 0
      # Consecutive query windows D whose distances a place's sequence score aggregates (1 =
      # single window). Range [1, 1000]. [ro]
      sequence_length: 25
      # Fewest steps of a sequence path inside the searchable entries for it to score (steps
      # before the map's first entry or in the excluded recent part carry no evidence).
      # Range [1, 1000]. [ro]
      min_steps: 10
      # Shortest recent sub-sequence a sequence score may use (adaptive depth: a revisit
      # that began fewer than D windows ago closes after this many; >= sequence_length =
      # off, the default: shorter sub-sequences cost R@1 on the Nordland training part).
      # Range [1, 1000]. [ro]
      min_depth: 25
      # Slowest speed ratio searched (map entries advanced per query window). Range [0.01,
      # 100]. [ro]
      speed_min: 0.8
      # Fastest speed ratio searched. Range [0.01, 100]. [ro]
      speed_max: 1.25
      # Speed ratios searched between speed_min and speed_max (geometric steps). Range [1,
      # 100]. [ro]
      speed_steps: 5
      # Nearest entries per query window kept for sequence rescoring (per-frame cost). Range
      # [1, 10000]. [ro]
      shortlist: 50
      # Accept when the best sequence score is at most this (1 = no limit). Range [0, 1].
      accept_score: 1.0
      # Accept when best / best-outside-its-neighbourhood score is at most this (-1 = the
      # map's calibrated threshold, else the one calibrated on Nordland; 1 = off). Range
      # [-1, 1].
      accept_ratio: -1.0
      # Map entries on each side of the best that the ratio test and agreement treat as the
      # same place. Range [0, 1e+06]. [ro]
      neighbourhood: 10
      # k of k-of-m agreement: the current best must agree with k of the last m detections.
      # Range [1, 1000]. [ro]
      agree_k: 3
      # m of k-of-m agreement (1 = off). Range [1, 1000]. [ro]
      agree_m: 3
    verify:
      # Verify the best candidates geometrically (needs local features in the map). [ro]
      enabled: true
      # Local features stored per map entry and extracted per query: orb, sift, or none. One
      # of: orb, sift, none. [ro]
      features: 'orb'
      # Most local features per image (RTAB-Map Vis/MaxFeatures and ORB-SLAM: 1000). Range
      # [8, 100000]. [ro]
      max_features: 1000
      # Images are shrunk so that their longer side is at most this (pixels) before
      # detection. Range [32, 16384]. [ro]
      max_side: 640
      # Images whose shorter side is below this (pixels) are not verifiable (ORB's border is
      # 31). Range [1, 16384]. [ro]
      min_side: 96
      # Lowe ratio test: best match distance below this times the second best (RTAB-Map:
      # 0.8). Range [0, 1].
      ratio: 0.8
      # Keep only mutual best matches (cross-check) after the ratio test.
      mutual: true
      # RANSAC inlier threshold in pixels of the detection image (ORB-SLAM's 95 % epipolar
      # test at 1 px noise: 1.96). Range [0.01, 100].
      ransac_px: 2.0
      # RANSAC iterations at most. Range [1, 1e+06].
      ransac_iters: 2000
      # A candidate is verified with at least this many RANSAC inliers (RTAB-Map
      # Vis/MinInliers). Range [8, 100000].
      min_inliers: 20
      # Candidates verified per query, best descriptor distance first. Range [0, 1000].
      top_k: 5
      # Stop at the first verified candidate, the rest off: the loop-closure decision reads
      # rank 1 alone, so ranks 2..top_k would cost a pair each per window for nothing (with
      # rerank, candidates nearer in descriptor distance than the verified one are still
      # tried).
      stop_at_verified: true
      # A best candidate verified by local features closes the loop even when the sequence
      # tests did not accept it (the distance gate still holds): the sequence thresholds are
      # calibrated for precision without verification (matching.decision). Off: accepted and
      # verified. The dense stage never closes this way.
      close_unaccepted: true
      # Localise a verified pair: its query frame is also tried against the map entries up
      # to this many places on either side of the claimed one (that the search could
      # return), and the pair becomes the one nearest the inlier-weighted centre of those
      # that verify (the published LoopClosure joins it). A path's rounding and speed put
      # the newest frame a place or so off. Chosen on the Corridor (development data) over
      # every query frame and claimed offset: 1 kept 64 of 66 right claims at +-2 frames and
      # moved 20 of 53 at +-3 into the tolerance; 2 moved 30 but let 7 right ones out. 0:
      # the claim. Range [0, 100].
      localise_radius: 1
      # How a window the sequence tests did not accept localises its verified pair: 'peak'
      # (the pair with the most inliers) or 'centre' (as accepted windows do). The centre
      # leans on the claim, which suits a sure claim: over every verified Corridor claim
      # within +-3 frames it kept 180 of 182 right ones and mended 19 of 53 off ones, the
      # peak 176 and 29, so the peak joins fewer wrong frames while under 89.6 % of the
      # claims are right (bench/study_localise.py; Corridor stream: the accepted windows'
      # rank 1 was right for 95 of 101, the unaccepted ones' for 1 of 6). One of: peak,
      # centre.
      localise_unaccepted: 'peak'
      # Claimed frame pairs tried per candidate, newest first (see centre_first); verified
      # when one pair is. The window claims that the query frame k before its newest shows
      # the map frame k before the entry's, the sequence that each earlier query window
      # showed the map window on the candidate's matched path (verification.window). 0 =
      # every claimed pair (up to matching.sequence_length + L - 1), L = the window's own, 1
      # = the newest frames. Range [0, 10000].
      window_pairs: 0
      # Frames with local features try an off-speed path's claims nearest its centre first
      # (verification.window.claim_order): a path fitted at a grid speed drifts from the
      # true one away from its centre, so its newest claim is its least sure (Corridor:
      # within +-2 frames for 46 of 49 off-speed paths, 12 windows back for 38 of 38). The
      # closure then joins an older query frame. Off: newest first.
      centre_first: true
      # Node: extract each frame's local features on a thread of their own while its window
      # is searched (off: on the verifier thread, adding to the window's verification time).
      # [ro]
      prefetch: true
      # Milliseconds of verification per query; candidates left when it is spent are
      # skipped. Range [0, 1e+06].
      budget_ms: 100.0
      # Order candidates verified first (each group by descriptor distance). Off by default:
      # the acceptance decision belongs to the sequence-best candidate, so a re-rank that
      # changes rank 1 withdraws it (see pipeline/live_verify.py).
      rerank: false
      # Focal length x in pixels of the source images (0: unknown; no relative pose then).
      # Range [0, 1e+06].
      fx: 0.0
      # Focal length y in pixels (0: unknown). Range [0, 1e+06].
      fy: 0.0
      # Principal point x in pixels (0: unknown). Range [0, 1e+06].
      cx: 0.0
      # Principal point y in pixels (0: unknown). Range [0, 1e+06].
      cy: 0.0
      # Node: sensor_msgs/CameraInfo topic giving the intrinsics (empty: use fx, fy, cx,
      # cy). [ro]
      camera_info_topic: ''
      # Local features: contrast-normalise the grey image with CLAHE before detection (helps
      # at night and in flat light; off keeps today's features). [ro]
      clahe: false
      # CLAHE clip limit (OpenCV's clipLimit; higher = stronger contrast boost). [ro]
      clahe_clip: 2.0
      # CLAHE tiles per image side. [ro]
      clahe_tiles: 8
      # Local features: images whose shorter side is below this (pixels) are upsampled to it
      # (at most to max_side) before detection, so ORB's pyramid and border leave corners to
      # find (0: never). Whether a frame is verifiable at all is min_side's, on the frame as
      # it comes. Range [0, 16384]. [ro]
      upsample_to: 480
      # Local features: ORB's FAST corner threshold (grey levels). ORB-SLAM detects at 20
      # and falls back to 7 where a cell has no corner (low contrast: night, flat indoor
      # light); with the max_features cap on the Harris ranking, detecting at 7 keeps the
      # strongest corners of a textured frame and still finds corners in a dark one
      # (OpenCV's default, and maps made before this setting: 20). ORB only. Range [1, 255].
      # [ro]
      fast_threshold: 7
      # Local features: SIFT descriptors as RootSIFT (L1-normalise, square root; compared
      # with L2 like SIFT's). Only with features: sift. [ro]
      rootsift: false
      # Dense verification (verification.dense), the cascade's second stage:
      # 'not_verifiable' verifies a pair on the backbone's own activation grids when its
      # frames are too small for local features (min_side). Too weak to close a loop alone
      # on such frames (far places of one traverse reach true places' inliers,
      # bench/results/ dense_threshold_nordland.md), it corroborates the ratio fallback: the
      # fallback closes only windows it verifies. 'off' leaves them to the fallback alone.
      # Maps store the grids only for the entries whose frames need them. One of: off,
      # not_verifiable. [ro]
      dense: 'not_verifiable'
      # Dense: the backbone layer whose grid is used ('': the backbone's first, most local
      # layer; it must be one the backbone computes, so the node needs no extra pass). [ro]
      dense_layer: ''
      # Dense: channels kept per grid cell, by a fixed random orthonormal projection (0:
      # all; all 576 of MobileNetV2's first layer: 226 kB per map entry as float16, 64: 25
      # kB but 5 wrong closures in 136 on Nordland validation,
      # bench/results/dense_storage_nordland.md). Range [0, 4096]. [ro]
      dense_dims: 0
      # Dense: a candidate is verified when at least this many of its newest dense_pairs
      # pairs are (1: with the ratio fallback beside it, no wrong closure on either Nordland
      # part). Range [1, 1000].
      dense_min_pairs: 1
      # Dense: claimed pairs a dense decision reads, newest first (5 = L: the window's own).
      # Range [1, 1000].
      dense_pairs: 5
      # Dense: candidates the dense stage verifies, best first (1: the decision reads rank 1
      # alone, and a pair costs about 6 ms; the others report not_verifiable). Range [0,
      # 1000].
      dense_top_k: 1
      # Dense verification (verification.dense): Lowe ratio on the backbone-grid
      # descriptors. [ro]
      dense_ratio: 0.9
      # Dense: the ratio test's second best lies farther than this many grid cells from the
      # best. [ro]
      dense_ratio_radius: 2
      # Dense: refine coarse matches on the finer layer when frames carry one. [ro]
      dense_refine: true
      # Dense: RANSAC model, fundamental or homography (fundamental: chosen on Nordland;
      # Corridor prefers homography). [ro]
      dense_model: 'fundamental'
      # Dense: inlier threshold in pixels of the original image (0: dense_ransac_cells x the
      # side of the finest grid cell in that image). [ro]
      dense_ransac_px: 0.0
      # Dense: inlier threshold in grid cells when dense_ransac_px is 0. [ro]
      dense_ransac_cells: 0.5
      # Dense: a pair refined on a finer layer is verified with at least this many RANSAC
      # inliers (83: chosen on Nordland training pairs; scenes differ, so calibrate per map:
      # Corridor needs about 140). [ro]
      dense_min_inliers: 83
      # Dense: the same for a pair matched on the coarse grid alone, as in the node (44: the
      # fewest with which the fallback closes no wrong window of the Nordland training
      # part). [ro]
      dense_min_inliers_coarse: 44
      # Dense: and when its inliers occupy at least this fraction of a dense_spread_grid x
      # dense_spread_grid partition of both images. [ro]
      dense_min_spread: 0.25
      # Dense: side of the spread partition, in cells. [ro]
      dense_spread_grid: 4
