"""
One configuration schema, shared by YAML files, CLI options and ROS node parameters.

Every section is a flat dataclass of scalars and lists so that it maps one-to-one onto ROS
parameters (``section.field``) and onto YAML (``section: {field: value}``).

The schema is the single source of what a field means: the ``#:`` comment above a field is
its help text (CLI ``--help``, node parameter description, ``config/vpr_node.yaml``), and
:func:`setting` attaches its valid range, its choices and whether the running node may change
it. :mod:`vdna_pr_ros.config_fields` reads both back; nothing else restates what a field
means (the tools only name the fields they offer as options).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from vdna_pr_ros.errors import ConfigError

#: The sections the node declares as parameters (``section.field``), in declaration order.
NODE_SECTIONS = ('node', 'backbone', 'vdna', 'descriptor', 'matching', 'verify')


def setting(default: Any, *, between: tuple[float, float] | None = None,
            choices: tuple[str, ...] = (), node_choices: tuple[str, ...] | None = None,
            dynamic: bool = False) -> Any:
    """
    Return a dataclass field with ``default`` and what else the schema knows of it.

    ``between``: the valid closed range ``(lo, hi)``; ``choices``: the valid values;
    ``node_choices``: the node's narrower set where it supports fewer (default: ``choices``);
    ``dynamic``: the running node applies a change (else the parameter is read-only: it shapes
    the model, the map or the topics, and a change needs a restart). A plain field is a
    read-only one without range or choices.
    """
    meta = {'between': between, 'choices': tuple(choices),
            'node_choices': tuple(choices if node_choices is None else node_choices),
            'dynamic': dynamic}
    return field(default=default, metadata=meta)


@dataclass
class BackboneConfig:
    """Which frozen feature extractor to run and which of its layers to read."""

    #: ``onnx`` (any ONNX graph), ``dinov2`` (HF dir / hub id or official .pth), ``tiny-random``.
    kind: str = setting('onnx', choices=('dinov2', 'onnx', 'tiny-random'))
    #: .onnx file, HF-format directory or hub id, or a facebookresearch ``.pth`` checkpoint.
    weights: str = ''
    #: DINOv2 size: vits14, vitb14, vitl14, vitg14 (ignored by other kinds).
    arch: str = setting('vitb14', choices=('vits14', 'vitb14', 'vitl14', 'vitg14'))
    #: Layer names to read; empty means the backbone's default list.
    layers: list[str] = field(default_factory=list)
    #: Square input side in pixels (DINOv2: a multiple of 14).
    image_size: int = setting(224, between=(8, 4096))
    #: Images per forward pass.
    batch_size: int = setting(8, between=(1, 1024))
    #: CPU threads for the backbone (0 = library default).
    threads: int = setting(0, between=(0, 1024))

    @classmethod
    def from_spec(cls, spec: str, **overrides: Any) -> 'BackboneConfig':
        """Parse ``kind:weights`` shorthands such as ``onnx:model.onnx`` or ``tiny-random``."""
        kind, _, weights = spec.partition(':')
        return cls(kind=kind, weights=weights, **overrides)


@dataclass
class VdnaConfig:
    """Visual DNA: per-neuron histograms over a window of consecutive frames."""

    #: Histogram bins per neuron (paper: 500).
    bins: int = setting(500, between=(2, 100_000))
    #: Frames per window (paper: L = 5).
    seq_len: int = setting(5, between=(1, 10_000))
    #: Calibration range expansion around the measured [min, max] (VDNA convention: 1.2).
    range_scale: float = setting(1.2, between=(1.0, 100.0))
    #: Calibration artefact path (empty: calibrate on the fly where a tool allows it).
    calibration: str = ''


@dataclass
class DescriptorConfig:
    """How a window's VDNA becomes a searchable vector."""

    #: Method name, e.g. ``vdna-pr``, ``vdna-quantile``; see ``vdna_pr_ros.methods``. Default
    #: vdna-quantile: with the default matching pipeline it ties the shipped E on the Nordland
    #: validation part (R@1 54.0 vs 53.8) at under half E's encoding cost (README).
    method: str = 'vdna-quantile'
    #: Encoder checkpoint for ``vdna-pr`` methods; empty: the shipped encoder (encoders/),
    #: or vdna-quantile (logged) when it does not fit the backbone and layers.
    checkpoint: str = ''
    #: Neuron selection: ``all``, a layer index ``12``, a range ``9:12``, or layer names.
    selection: str = 'all'
    #: Quantiles per neuron for the training-free quantile encoder.
    quantiles: int = setting(4, between=(1, 10_000))


@dataclass
class EncoderConfig:
    """Shape of the shared 1D-CNN encoder E and of the training head W."""

    #: Code size per neuron (paper: h = 4).
    code_dim: int = 4
    #: Output size of the linear training head W (paper: d = 128).
    head_dim: int = 128
    #: Channel widths of the six conv layers (sized for the CPU budget, see encoder/model.py).
    channels: list[int] = field(default_factory=lambda: [4, 8, 8, 16, 16, 16])
    #: Hidden sizes of the first two linear layers.
    hidden: list[int] = field(default_factory=lambda: [32, 16])
    #: Kernel sizes of the six conv layers; a 0 first entry means ceil(bins / 20) (patchify).
    kernels: list[int] = field(default_factory=lambda: [0, 3, 3, 3, 3, 3])
    #: Strides of the six conv layers; a 0 first entry means the first kernel size.
    strides: list[int] = field(default_factory=lambda: [0, 2, 2, 1, 1, 1])


@dataclass
class TrainConfig:
    """Triplet training with hard-negative mining (paper III-C)."""

    #: Training epochs (validation and checkpoint after each).
    epochs: int = 5
    lr: float = 1e-3
    weight_decay: float = 1e-2
    margin: float = 0.1
    #: Random seed of the initialisation, the mining and the sampling.
    seed: int = 0
    #: Mining cache sizes and schedule (paper: 1000 queries, 5000 negatives, 500 kept, 1500).
    cache_queries: int = 1000
    cache_negatives: int = 5000
    keep_hardest: int = 500
    refresh_every: int = 1500
    positives_per_triplet: int = 1
    negatives_per_triplet: int = 5
    #: Divide each triplet's distances by their mean before the margin: shrinking every
    #: distance (the collapse hard negatives drive weak features to) then no longer pays.
    scale_invariant: bool = False
    #: Negatives are drawn at random among this many hardest ones (0 = the hardest, paper).
    negatives_from_top: int = 0
    batch_triplets: int = 4
    #: Ground truth: positives within this many frames (index GT) or metres (metric GT).
    pos_frames: int = 1
    neg_frames: int = 10
    pos_metres: float = 10.0
    neg_metres: float = 25.0
    #: Neurons sampled per step (0 = all); a cheap, unbiased way to train on a CPU.
    neurons_per_step: int = 0
    #: Where best.pt and last.pt go.
    out_dir: str = 'runs/train'
    #: Traverses of one route (image folders or bags, same frame index = same place).
    traverses: list[str] = field(default_factory=list)
    #: Name of the last training frame of each traverse; later frames validate ('' = last 20 %).
    split_after: str = ''
    #: Ground truth: ``frames`` (frame-index tolerance) or ``metres`` (needs poses).
    gt: str = 'frames'
    #: Where per-frame feature caches are kept (one per traverse + calibration).
    cache_dir: str = 'runs/cache'
    #: Calibrate on every N-th training frame when no vdna.calibration file is given.
    calibration_every: int = 8
    #: What the triplet loss sees: ``head`` (W's output, paper) or ``codes`` (E's codes).
    loss_on: str = setting('head', choices=('head', 'codes'))
    #: Neurons used to describe windows while mining (0 = all); a fixed random subset.
    mining_neurons: int = 0
    #: Neurons used for the per-epoch validation (0 = all); a fixed random subset.
    val_neurons: int = 0
    #: Steps teaching E the EMD geometry before triplet training (0 = off): code distances
    #: regress onto the exact 1-D EMD between the same neuron's histograms in two windows.
    pretrain_steps: int = 0
    #: Window pairs per pretraining step (half across-season positives, half random).
    pretrain_pairs: int = 16
    #: Learning rate of the EMD warm start (0 = ``lr``).
    pretrain_lr: float = 0.0
    #: Triplets per epoch (0 = one per query window with a positive).
    triplets_per_epoch: int = 0
    #: Validation descriptor that picks the best checkpoint: ``codes`` (vdna-pr) or ``head``.
    select_by: str = 'codes'
    #: Stop (validate, save) once training has run this many minutes (0 = no limit).
    max_minutes: float = 0.0
    #: Loss: ``triplet`` (paper, hard-negative mining) or ``contrastive`` (batch InfoNCE over
    #: places, see vdna_pr_ros/training/contrastive.py).
    loss: str = setting('triplet', choices=('triplet', 'contrastive'))
    #: Places per contrastive step (each seen in two traverses).
    batch_places: int = 128
    #: Contrastive steps per epoch (validation and checkpoint after each epoch).
    steps_per_epoch: int = 100
    #: Weight of the EMD-geometry term next to the contrastive loss (0 = off).
    emd_weight: float = 0.0
    #: What the EMD geometry fits: ``distance`` (||E(a) - E(b)|| ~ EMD) or ``squared``
    #: (||E(a) - E(b)||^2 ~ EMD: a descriptor's squared L2 is then the mean EMD).
    emd_target: str = 'distance'
    #: Stop after this many epochs without a better validation Recall@1 (0 = never).
    patience: int = 0


@dataclass
class MapConfig:
    """
    How reference maps are built (``vdna-pr-map``).

    Frame selection (every N-th frame / second / metre) is a source option
    (``--map-every-n``, ``--map-every-seconds``, ``--map-every-metres``); the search index
    settings that the node and ``vdna-pr-eval --map`` share are ``node.index`` and
    ``node.index_approx_above``.
    """

    #: Every N-th window becomes a map entry (1 = all).
    every_n: int = 1
    #: Compact descriptors: PCA + whitening to this many dims, fitted on the map traverse
    #: and stored in the map (0 = keep the full descriptors); capped by the traverse's rank.
    compact_dim: int = 0
    #: Whitening exponent of the compact projection: 0 = plain PCA, 1 = full whitening.
    compact_whiten: float = 0.5


@dataclass
class MatchingConfig:
    """Domain normalisation, sequence matching and acceptance (vdna_pr_ros.matching)."""

    #: Domain normalisation before search: none, center, standardise or whiten:<d>.
    normalisation: str = 'standardise'
    #: Query statistics: causal (running estimate, the node's) or batch (whole traverse,
    #: studies only).
    query_stats: str = setting('causal', choices=('causal', 'batch'),
                               node_choices=('causal',))
    #: Pseudo-count of the map statistics that warm-start the running query estimate
    #: (windows).
    warmup: int = setting(20, between=(0, 1_000_000))
    #: Effective memory of the running estimate in windows (0 = all windows since the start).
    memory: int = setting(0, between=(0, 1_000_000_000))
    #: Consecutive query windows D whose distances a place's sequence score aggregates
    #: (1 = single window).
    sequence_length: int = setting(25, between=(1, 1000))
    #: Fewest steps of a sequence path inside the searchable entries for it to score (steps
    #: before the map's first entry or in the excluded recent part carry no evidence).
    min_steps: int = setting(10, between=(1, 1000))
    #: Shortest recent sub-sequence a sequence score may use (adaptive depth: a revisit that
    #: began fewer than D windows ago closes after this many; >= sequence_length = off, the
    #: default: shorter sub-sequences cost R@1 on the Nordland training part).
    min_depth: int = setting(25, between=(1, 1000))
    #: Slowest speed ratio searched (map entries advanced per query window).
    speed_min: float = setting(0.8, between=(0.01, 100.0))
    #: Fastest speed ratio searched.
    speed_max: float = setting(1.25, between=(0.01, 100.0))
    #: Speed ratios searched between speed_min and speed_max (geometric steps).
    speed_steps: int = setting(5, between=(1, 100))
    #: Nearest entries per query window kept for sequence rescoring (per-frame cost).
    shortlist: int = setting(50, between=(1, 10_000))
    #: Accept when the best sequence score is at most this (1 = no limit).
    accept_score: float = setting(1.0, between=(0.0, 1.0), dynamic=True)
    #: Accept when best / best-outside-its-neighbourhood score is at most this (-1 = the
    #: map's calibrated threshold, else the one calibrated on Nordland; 1 = off).
    accept_ratio: float = setting(-1.0, between=(-1.0, 1.0), dynamic=True)
    #: Map entries on each side of the best that the ratio test and agreement treat as the
    #: same place.
    neighbourhood: int = setting(10, between=(0, 1_000_000))
    #: k of k-of-m agreement: the current best must agree with k of the last m detections.
    agree_k: int = setting(3, between=(1, 1000))
    #: m of k-of-m agreement (1 = off).
    agree_m: int = setting(3, between=(1, 1000))


@dataclass
class NodeConfig:
    """ROS node behaviour (topics, QoS, thresholds); see config/vpr_node.yaml."""

    #: Camera topic to subscribe to.
    image_topic: str = '/camera/image_raw'
    #: ``raw`` (sensor_msgs/Image) or ``compressed`` (sensor_msgs/CompressedImage).
    image_transport: str = setting('raw', choices=('raw', 'compressed'))
    #: ``best_available`` (reliable with reliable publishers, so large raw frames arrive;
    #: best effort once a best-effort camera appears), ``sensor_data`` (best effort) or
    #: ``reliable``.
    qos: str = setting('best_available', choices=('best_available', 'sensor_data', 'reliable'))
    #: Prebuilt map from vdna-pr-map (empty: start with an empty map; needs online true).
    map_path: str = ''
    #: frame_id of map poses (~/candidate_poses, ~/markers, map_frame_id of the messages).
    map_frame: str = setting('map', dynamic=True)
    #: Candidates published per query.
    top_k: int = setting(5, between=(1, 1000), dynamic=True)
    #: Also require the best candidate's single-window distance (normalised space) to be at
    #: most this before accepting it (0 = no distance gate; see the matching section).
    accept_distance: float = setting(0.0, between=(0.0, 1e9), dynamic=True)
    #: Seconds: frames closer than this to the last one used are skipped (0 = use all).
    min_stamp_gap: float = setting(0.0, between=(0.0, 3600.0), dynamic=True)
    #: Seconds: a larger stamp gap between frames restarts the window (0 = never).
    max_frame_gap: float = setting(2.0, between=(0.0, 3600.0), dynamic=True)
    #: Online loop closure: add the node's own windows to the map while driving.
    online: bool = setting(False, dynamic=True)
    #: Online: add every N-th window.
    add_every: int = setting(1, between=(1, 1_000_000), dynamic=True)
    #: Online: add a window once the robot moved this far (metres, needs odom_topic; 0 = off).
    add_every_metres: float = setting(0.0, between=(0.0, 1e6), dynamic=True)
    #: nav_msgs/Odometry topic giving poses for entries added online (empty = none).
    odom_topic: str = ''
    #: Online: entries added less than this many seconds before the query are not searched.
    exclude_recent_s: float = setting(30.0, between=(0.0, 1e9), dynamic=True)
    #: Online: the newest N entries added online are not searched.
    exclude_recent_entries: int = setting(0, between=(0, 1_000_000_000), dynamic=True)
    #: Map file written at shutdown and by ~/save_map (empty: no save at shutdown, and
    #: ~/save_map writes map_path).
    save_map_on_shutdown: str = setting('', dynamic=True)
    #: Let saves replace a file that holds another map (else refused; at shutdown the map
    #: goes to a timestamped file beside it instead).
    overwrite_map: bool = setting(False, dynamic=True)
    #: Publish ~/match_image (query and best match side by side).
    publish_match_image: bool = setting(False, dynamic=True)
    #: Deprecated, removed in the next version: also publish the candidates JSON document
    #: (std_msgs/String, vdna_pr_ros/ros/candidates.py) on ~/candidates_json.
    publish_json: bool = setting(False, dynamic=True)
    #: Seconds between /diagnostics messages.
    diagnostics_period: float = setting(1.0, between=(0.01, 3600.0), dynamic=True)
    #: Frames per second the camera publishes (0 = unknown: estimated from the stamps). Lost
    #: frames are counted from stamp gaps against it, and /diagnostics warns when frames
    #: arrive at below 90 % of it.
    expected_rate_hz: float = setting(0.0, between=(0.0, 10000.0), dynamic=True)
    #: Largest accepted image (width x height); bigger messages are rejected as 'huge'.
    max_image_pixels: int = setting(50_000_000, between=(1, 1_000_000_000), dynamic=True)
    #: Map search (node and vdna-pr-eval --map): flat (exact), approx (IVF shortlist + exact
    #: re-ranking) or auto.
    index: str = setting('auto', choices=('auto', 'flat', 'approx'))
    #: With index auto: entries from which the approximate index is used (trained once).
    index_approx_above: int = setting(5000, between=(2, 1_000_000_000))
    #: vdna-quantile: keep the window as per-activation bin indices with incremental sums
    #: (bit-identical descriptors, several times less work per frame); false: the reference
    #: dense-count window. Other methods always use the reference window.
    incremental_window: bool = True
    #: Worker threads per frame: 2 runs the backbone of the next frame beside the window,
    #: search and publishing of this one (stamp order kept), and backbone.threads 0 then
    #: means all CPUs but one; 1: one thread does everything.
    pipeline_threads: int = setting(2, between=(1, 2))
    #: Shared map store for online entries: '' = the node's own map (map_path + online
    #: entries in memory, as before); 'milvus:fleet.db' (embedded), 'milvus:http://HOST:19530'
    #: (server shared by robots), or 'file:map.pt'. Searched beside the prebuilt map.
    map_store: str = ''
    #: Robot name stored with this node's entries ('' = the node's namespace and name).
    robot_id: str = ''
    #: Session name stored with this node's entries ('' = robot_id + the start time).
    session_id: str = ''
    #: With map_store: search only other robots' entries (else also this robot's older ones).
    store_other_robots_only: bool = setting(False, dynamic=True)


@dataclass
class VerifyConfig:
    """Geometric verification of candidates with local features (see vdna_pr_ros.verification)."""

    #: Verify the best candidates geometrically (needs local features in the map).
    enabled: bool = True
    #: Local features stored per map entry and extracted per query: orb, sift, or none.
    features: str = setting('orb', choices=('orb', 'sift', 'none'))
    #: Most local features per image (RTAB-Map Vis/MaxFeatures and ORB-SLAM: 1000).
    max_features: int = setting(1000, between=(8, 100_000))
    #: Images are shrunk so that their longer side is at most this (pixels) before detection.
    max_side: int = setting(640, between=(32, 16384))
    #: Images whose shorter side is below this (pixels) are not verifiable (ORB's border is 31).
    min_side: int = setting(96, between=(1, 16384))
    #: Lowe ratio test: best match distance below this times the second best (RTAB-Map: 0.8).
    ratio: float = setting(0.8, between=(0.0, 1.0), dynamic=True)
    #: Keep only mutual best matches (cross-check) after the ratio test.
    mutual: bool = setting(True, dynamic=True)
    #: RANSAC inlier threshold in pixels of the detection image (ORB-SLAM's 95 % epipolar test
    #: at 1 px noise: 1.96).
    ransac_px: float = setting(2.0, between=(0.01, 100.0), dynamic=True)
    #: RANSAC iterations at most.
    ransac_iters: int = setting(2000, between=(1, 1_000_000), dynamic=True)
    #: A candidate is verified with at least this many RANSAC inliers (RTAB-Map Vis/MinInliers).
    min_inliers: int = setting(20, between=(8, 100_000), dynamic=True)
    #: Candidates verified per query, best descriptor distance first.
    top_k: int = setting(5, between=(0, 1000), dynamic=True)
    #: Stop at the first verified candidate, the rest ``off``: the loop-closure decision reads
    #: rank 1 alone, so ranks 2..top_k would cost a pair each per window for nothing (with
    #: rerank, candidates nearer in descriptor distance than the verified one are still tried).
    stop_at_verified: bool = setting(True, dynamic=True)
    #: A best candidate verified by local features closes the loop even when the sequence
    #: tests did not accept it (the distance gate still holds): the sequence thresholds are
    #: calibrated for precision without verification (matching.decision). Off: accepted
    #: and verified. The dense stage never closes this way.
    close_unaccepted: bool = setting(True, dynamic=True)
    #: Localise a verified pair: its query frame is also tried against the map entries up to
    #: this many places on either side of the claimed one (that the search could return),
    #: and the pair becomes the one nearest the inlier-weighted centre of those that verify
    #: (the published LoopClosure joins it). A path's rounding and speed put the newest
    #: frame a place or so off. Chosen on the Corridor (development data) over every query
    #: frame and claimed offset: 1 kept 64 of 66 right claims at +-2 frames and moved 20 of
    #: 53 at +-3 into the tolerance; 2 moved 30 but let 7 right ones out. 0: the claim.
    localise_radius: int = setting(1, between=(0, 100), dynamic=True)
    #: How a window the sequence tests did not accept localises its verified pair: 'peak'
    #: (the pair with the most inliers) or 'centre' (as accepted windows do). The centre
    #: leans on the claim, which suits a sure claim: over every verified Corridor claim
    #: within +-3 frames it kept 180 of 182 right ones and mended 19 of 53 off ones, the
    #: peak 176 and 29, so the peak joins fewer wrong frames while under 89.6 % of the
    #: claims are right (bench/study_localise.py; Corridor stream: the accepted windows'
    #: rank 1 was right for 95 of 101, the unaccepted ones' for 1 of 6).
    localise_unaccepted: str = setting('peak', choices=('peak', 'centre'), dynamic=True)
    #: Claimed frame pairs tried per candidate, newest first (see centre_first); verified
    #: when one pair is. The window claims that the query frame k before its newest shows the
    #: map frame k before the entry's, the sequence that each earlier query window showed the
    #: map window on the candidate's matched path (verification.window). 0 = every claimed pair
    #: (up to matching.sequence_length + L - 1), L = the window's own, 1 = the newest frames.
    window_pairs: int = setting(0, between=(0, 10_000), dynamic=True)
    #: Frames with local features try an off-speed path's claims nearest its centre first
    #: (verification.window.claim_order): a path fitted at a grid speed drifts from the
    #: true one away from its centre, so its newest claim is its least sure (Corridor: within
    #: +-2 frames for 46 of 49 off-speed paths, 12 windows back for 38 of 38). The closure
    #: then joins an older query frame. Off: newest first.
    centre_first: bool = setting(True, dynamic=True)
    #: Node: extract each frame's local features on a thread of their own while its window
    #: is searched (off: on the verifier thread, adding to the window's verification time).
    prefetch: bool = True
    #: Milliseconds of verification per query; candidates left when it is spent are skipped.
    budget_ms: float = setting(100.0, between=(0.0, 1e6), dynamic=True)
    #: Order candidates verified first (each group by descriptor distance). Off by default:
    #: the acceptance decision belongs to the sequence-best candidate, so a re-rank that
    #: changes rank 1 withdraws it (see pipeline/live_verify.py).
    rerank: bool = setting(False, dynamic=True)
    #: Focal length x in pixels of the source images (0: unknown; no relative pose then).
    fx: float = setting(0.0, between=(0.0, 1e6), dynamic=True)
    #: Focal length y in pixels (0: unknown).
    fy: float = setting(0.0, between=(0.0, 1e6), dynamic=True)
    #: Principal point x in pixels (0: unknown).
    cx: float = setting(0.0, between=(0.0, 1e6), dynamic=True)
    #: Principal point y in pixels (0: unknown).
    cy: float = setting(0.0, between=(0.0, 1e6), dynamic=True)
    #: Node: sensor_msgs/CameraInfo topic giving the intrinsics (empty: use fx, fy, cx, cy).
    camera_info_topic: str = ''
    #: Local features: contrast-normalise the grey image with CLAHE before detection (helps
    #: at night and in flat light; off keeps today's features).
    clahe: bool = False
    #: CLAHE clip limit (OpenCV's clipLimit; higher = stronger contrast boost).
    clahe_clip: float = 2.0
    #: CLAHE tiles per image side.
    clahe_tiles: int = 8
    #: Local features: images whose shorter side is below this (pixels) are upsampled to it
    #: (at most to max_side) before detection, so ORB's pyramid and border leave corners to
    #: find (0: never). Whether a frame is verifiable at all is min_side's, on the frame as
    #: it comes.
    upsample_to: int = setting(480, between=(0, 16384))
    #: Local features: ORB's FAST corner threshold (grey levels). ORB-SLAM detects at 20
    #: and falls back to 7 where a cell has no corner (low contrast: night, flat indoor
    #: light); with the max_features cap on the Harris ranking, detecting at 7 keeps the
    #: strongest corners of a textured frame and still finds corners in a dark one (OpenCV's
    #: default, and maps made before this setting: 20). ORB only.
    fast_threshold: int = setting(7, between=(1, 255))
    #: Local features: SIFT descriptors as RootSIFT (L1-normalise, square root; compared with
    #: L2 like SIFT's). Only with features: sift.
    rootsift: bool = False
    #: Dense verification (verification.dense), the cascade's second stage: 'not_verifiable'
    #: verifies a pair on the backbone's own activation grids when its frames are too small
    #: for local features (min_side). Too weak to close a loop alone on such frames (far
    #: places of one traverse reach true places' inliers, bench/results/
    #: dense_threshold_nordland.md), it corroborates the ratio fallback: the fallback closes
    #: only windows it verifies. 'off' leaves them to the fallback alone. Maps store the grids
    #: only for the entries whose frames need them.
    dense: str = setting('not_verifiable', choices=('off', 'not_verifiable'))
    #: Dense: the backbone layer whose grid is used ('': the backbone's first, most local
    #: layer; it must be one the backbone computes, so the node needs no extra pass).
    dense_layer: str = ''
    #: Dense: channels kept per grid cell, by a fixed random orthonormal projection (0: all;
    #: all 576 of MobileNetV2's first layer: 226 kB per map entry as float16, 64: 25 kB but
    #: 5 wrong closures in 136 on Nordland validation, bench/results/dense_storage_nordland.md).
    dense_dims: int = setting(0, between=(0, 4096))
    #: Dense: a candidate is verified when at least this many of its newest dense_pairs pairs
    #: are (1: with the ratio fallback beside it, no wrong closure on either Nordland part).
    dense_min_pairs: int = setting(1, between=(1, 1000), dynamic=True)
    #: Dense: claimed pairs a dense decision reads, newest first (5 = L: the window's own).
    dense_pairs: int = setting(5, between=(1, 1000), dynamic=True)
    #: Dense: candidates the dense stage verifies, best first (1: the decision reads rank 1
    #: alone, and a pair costs about 6 ms; the others report not_verifiable).
    dense_top_k: int = setting(1, between=(0, 1000), dynamic=True)
    #: Dense verification (verification.dense): Lowe ratio on the backbone-grid descriptors.
    dense_ratio: float = 0.9
    #: Dense: the ratio test's second best lies farther than this many grid cells from the best.
    dense_ratio_radius: int = 2
    #: Dense: refine coarse matches on the finer layer when frames carry one.
    dense_refine: bool = True
    #: Dense: RANSAC model, fundamental or homography (fundamental: chosen on Nordland;
    #: Corridor prefers homography).
    dense_model: str = 'fundamental'
    #: Dense: inlier threshold in pixels of the original image (0: dense_ransac_cells x the
    #: side of the finest grid cell in that image).
    dense_ransac_px: float = 0.0
    #: Dense: inlier threshold in grid cells when dense_ransac_px is 0.
    dense_ransac_cells: float = 0.5
    #: Dense: a pair refined on a finer layer is verified with at least this many RANSAC
    #: inliers (83: chosen on Nordland training pairs; scenes differ, so calibrate per map:
    #: Corridor needs about 140).
    dense_min_inliers: int = 83
    #: Dense: the same for a pair matched on the coarse grid alone, as in the node (44: the
    #: fewest with which the fallback closes no wrong window of the Nordland training part).
    dense_min_inliers_coarse: int = 44
    #: Dense: and when its inliers occupy at least this fraction of a dense_spread_grid x
    #: dense_spread_grid partition of both images.
    dense_min_spread: float = 0.25
    #: Dense: side of the spread partition, in cells.
    dense_spread_grid: int = 4


@dataclass
class Config:
    """The whole schema; YAML files hold any subset of its sections."""

    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    vdna: VdnaConfig = field(default_factory=VdnaConfig)
    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    maps: MapConfig = field(default_factory=MapConfig)
    node: NodeConfig = field(default_factory=NodeConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    verify: VerifyConfig = field(default_factory=VerifyConfig)


def _coerce(section_name: str, cls: type, values: dict) -> Any:
    if not isinstance(values, dict):
        raise ConfigError(f'section {section_name!r}: expected a mapping, got {values!r}')
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - set(known))
    if unknown:
        raise ConfigError(
            f'section {section_name!r}: unknown key(s) {unknown}; valid keys: {sorted(known)}')
    default = cls()
    kwargs = {}
    for name, value in values.items():
        expected = type(getattr(default, name))
        if expected is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if expected is list and isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, expected) or (expected is int and isinstance(value, bool)):
            raise ConfigError(
                f'{section_name}.{name}: expected {expected.__name__}, got {value!r}')
        kwargs[name] = value
    return cls(**kwargs)


def config_from_dict(data: dict | None) -> Config:
    """Build a :class:`Config` from nested dicts, rejecting unknown sections and keys."""
    data = data or {}
    sections = {f.name: f for f in dataclasses.fields(Config)}
    unknown = sorted(set(data) - set(sections))
    if unknown:
        raise ConfigError(f'unknown config section(s) {unknown}; valid: {sorted(sections)}')
    kwargs = {}
    for name, f in sections.items():
        if name in data:
            kwargs[name] = _coerce(name, f.default_factory, data[name])
    return Config(**kwargs)


def load_config(path: str | Path | None) -> Config:
    """Load a YAML config file (plain sections, or the ROS ``/**: ros__parameters:`` layout)."""
    if not path:
        return Config()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except FileNotFoundError:
        raise ConfigError(f'config file {str(path)!r} does not exist') from None
    except yaml.YAMLError as err:
        raise ConfigError(f'config file {str(path)!r} is not valid YAML: {err}') from err
    if isinstance(data, dict) and len(data) == 1:
        (only,) = data.values()
        if isinstance(only, dict) and 'ros__parameters' in only:
            data = only['ros__parameters']
    try:
        return config_from_dict(data)
    except ConfigError as err:
        raise ConfigError(f'{path}: {err}') from err


def config_to_dict(cfg: Config) -> dict:
    """Nested plain dict of a config (for YAML, JSON and artefact metadata)."""
    return dataclasses.asdict(cfg)
