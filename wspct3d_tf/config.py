"""Typed configs: YAML files under `configs/` loaded into dataclasses, validated on load.

A config file may name a parent with `_base_: other.yaml` (relative to itself);
the child's keys override the parent's, section by section. Unknown keys and
values of the wrong type are errors that name the key and the file.

Every constant has VS3D's (or the WSPCT3D paper's) default, with its origin in a
comment. Models never see config objects: builders unpack them into arguments.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from wspct3d_tf.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"
CUE_POINTS = ("lidar", "map")  # the returns of the student's front / back cue (StudentConfig.cue_points)
CROP_FRAMES = ("velodyne", "ray", "proposal")  # the axes of the student's centred crop x, y (StudentConfig.crop_frame)
ROTATION_TARGETS = ("teacher", "axis")  # the student's rotation target (DistillConfig.rotation_target)
PROPOSAL_AXES = ("box", "geometric")  # what the "proposal" crop frame's axis is (StudentConfig.proposal_axis)
ROTATION_FRAMES = ("rotation_y", "local")  # what a student's rotation bins measure (StudentConfig.rotation_frame)
LR_SCHEDULES = ("exponential", "cosine")  # DistillConfig.lr_schedule
# Options of ours, each against the paper's / VS3D's value. Tables name the ones a run sets
# (`options_of_ours`), so a reader sees what of ours a row learned with. The yaw options change what
# the student's own yaw is (its frame, its inputs, its target): a row trained with any of them is not
# called the paper's method.
YAW_OPTIONS_OF_OURS = {"student.crop_frame": "velodyne", "student.direction_cue": False,
                       "student.cue_head": False, "distill.rotation_target": "teacher"}
OPTIONS_OF_OURS = {
    **YAW_OPTIONS_OF_OURS,
    "student.rotation_frame": "rotation_y", "student.fusion": "flatten", "student.position_input": False,
    "student.map_roi": True, "student.rotation_dropout": 0.0, "distill.crop_jitter": 0.0, "distill.mirror_augment": 0.0,
    "distill.world_rotation": 0.0, "distill.rotation_weight": 5.0, "distill.teacher_flip": False,
    "distill.student_flip": False,
    "distill.ema_momentum": 0.0, "distill.lr_schedule": "exponential", "distill.rotation_loss": "vs3d",
    "distill.train_anchors": "all", "distill.student_batch": "compact", "distill.detect_anchors": "all", "distill.teacher_stages": 2,
    "teacher.dropout": 0.0, "teacher.viewpoint_loss": "vs3d",
}
_VARIANTS_1_5_ONLY = ("student.fusion",)  # VS3D's student (variant 0) has no such choice to make
# VS3D's teacher (teacher/model.py) has no dropout; WSPCT3D's VGG16 keeps VGG's 0.5, so the key is ours
# only for `teacher.architecture: vs3d`.
_VS3D_TEACHER_ONLY = ("teacher.dropout",)


@dataclasses.dataclass
class DataConfig:
    root: str = "data/synthetic"          # KITTI object folder (holds training/, ImageSets/)
    train_split: str = "train"            # ImageSets/train.txt (3712 frames on KITTI)
    val_split: str = "val"                # ImageSets/val.txt (3769 frames on KITTI)
    cache_dir: str = ""                   # derived data (XYZ maps, planes, proposals); "" = ROOT/cache
    classes: list = dataclasses.field(default_factory=lambda: ["Car"])  # classes the model is trained for


@dataclasses.dataclass
class XYZMapConfig:
    height: int = 64                      # VS3D map rows
    width: int = 512                      # VS3D map columns
    h_res: float = 1.0 / 400.0            # rad per column (VS3D)
    v_res: float = 7.5e-3                 # rad per row (VS3D)
    center_col: int = 256                 # column of azimuth 0 (straight ahead)
    zero_row: int = 8                     # row of elevation 0; rows grow downwards
    max_azimuth: float = 0.64             # |azimuth| < 0.64 rad (VS3D)
    min_elevation: float = -0.42          # elevation in (-0.42, 0.06) rad (VS3D)
    max_elevation: float = 0.06           # (VS3D)
    max_x: float = 74.0                   # keep points with 0 < x < 74 m (VS3D)
    channels: list = dataclasses.field(default_factory=lambda: ["x", "y", "z", "range", "reflectance"])
    # ^ VS3D's five; the paper's three are ["height", "range", "reflectance"]
    dense_fill: bool = True               # interpolate empty cells down each column (VS3D)


@dataclasses.dataclass
class PlaneConfig:
    ransac_iterations: int = 200          # RANSAC trials on low points (ours; all drawn at once)
    inlier_threshold: float = 0.15        # m, point-to-plane distance counted as inlier (ours)
    low_point_height: float = -1.2        # velodyne z below which points are ground candidates (ours: road -1.73)
    min_inlier_ratio: float = 0.3         # below: fit is poor -> fallback plane with a warning (ours)
    max_tilt_deg: float = 10.0            # plane normals tilted further than this are rejected (ours)
    fallback_height: float = 1.73         # m, sensor height: fallback plane velodyne z = -1.73 (KITTI mount)
    max_fit_distance: float = 40.0        # m, only ground candidates nearer than this (ours: far road bends)
    max_fit_points: int = 4000            # random subset of candidates scored per RANSAC trial (ours: speed)
    seed: int = 0                         # RANSAC sampling seed


@dataclasses.dataclass
class UPMConfig:
    x_range: list = dataclasses.field(default_factory=lambda: [-35.0, 35.0])  # camera x, m (VS3D)
    z_range: list = dataclasses.field(default_factory=lambda: [0.0, 70.0])    # camera z, m (VS3D)
    grid_step: float = 0.2                # m; 350 x 350 = 122,500 anchors (VS3D)
    anchor_lift: float = 0.4              # m above the road where the anchor is probed (VS3D filt y_offset -0.4)
    lift_jitter: float = 0.2              # also probe +-0.2 m, take the max (ours: VS3D's filt_shift, which its
    # ^ main.py never calls; main.py probes 0.4 m only. Kept: hills and curbs move the road by 0.1-0.2 m)
    range_offset: float = 1.5             # m, visible surface ~1.5 m closer than anchor (VS3D)
    range_sigma: float = 0.5              # m, width of the density score Gaussian (VS3D)
    train_score_threshold: float = 0.9    # keep anchors scoring > 0.9 in training (VS3D)
    test_score_threshold: float = 0.8     # ... and > 0.8 at test (VS3D)
    test_anchor_stride: int = 1           # test: align every k-th anchor along x and z (VS3D 1; 2 = 4x faster)
    box_size: list = dataclasses.field(default_factory=lambda: [1.45, 1.55, 4.00])  # h, w, l car (VS3D)
    first_crop_size: list = dataclasses.field(default_factory=lambda: [1.5, 2.5, 2.5])  # h, w, l (VS3D)
    patch_size: int = 32                  # front-view patch side for D_c (VS3D crop)
    align_patch_size: int = 16            # crop side for alignment / rotation / wholeness (ours: speed)
    ground_margin: float = 0.2            # m; points lower than this above the box bottom are road (ours)
    align_search_margin: float = 0.5      # m footprint growth when collecting points to align to (ours: small
    #                                       steps do not jump onto a neighbour; measured on synthetic val)
    align_iterations: int = 2             # point-alignment passes (ours; VS3D one): 2 x 0.5 m reach a side face
    dedupe_step: float = 0.1              # m; aligned boxes this close are one box (ours: speed)
    dedupe_angle: float = 0.05            # rad; ... with yaws this close (ours)
    vote_step: float = 0.2                # m; aligned boxes this close vote for each other (ours, NMS order)
    face_tolerance: float = 0.2           # m; inside points this near a sensor-facing face fit it (ours, NMS order)
    normal_col_offset: int = 2            # columns each side for map normals (ours: 1/400 rad is noisy)
    normal_max_jump: float = 1.0          # m; longer map-row tangents are silhouettes, not faces (ours)
    default_rotation_y: float = 1.5708    # yaw when no face is seen: along the ego road (ours, KITTI prior)
    short_face_std: float = 0.6           # m point spread; above = a car side is visible (ours: 2.2 m / sqrt 12)
    density_threshold: float = 0.1        # delta: anchors with D_c < delta removed (VS3D final density)
    wholeness_epsilon: float = 0.2        # enlarge survivors by (1 + epsilon) (paper; value ours)
    wholeness_ratio: float = 1.5          # enlarged box with > ratio x points = partial object (ours)
    rotation_step: float = 0.03           # rad; try r + k * 0.03, k in -4..4 (VS3D rotation_align)
    rotation_steps: int = 4               # k in -4..4 (VS3D rotation_align)
    normal_cos: float = 0.8               # normals within cos > 0.8 of a face normal count (VS3D)
    nms_iou: float = 0.3                  # image-box NMS IoU (VS3D)
    max_proposals: int = 128              # per frame after NMS (VS3D)
    min_score: float = 0.05               # final detections: score >= 0.05 (VS3D)
    min_density: float = 0.1              # final detections: density >= 0.1 (VS3D)


@dataclasses.dataclass
class UVPMConfig:
    num_input_points: int = 1024          # anchors fed to PointNet++, padded; more are thinned to the 0.4 m grid (speed, ours)
    feature_channels: int = 58            # per-anchor features (paper); see proposals/uvpm_features.py
    feature_patch_size: int = 8           # G x G map samples per anchor probe box (ours; 16 was 4x slower, issue 14)
    feature_lifts: list = dataclasses.field(default_factory=lambda: [0.2, 0.4, 0.6])  # m, VS3D's 0.4 +- 0.2
    sa_npoints: list = dataclasses.field(default_factory=lambda: [512, 256, 128, 64])
    # ^ SA centres (ours): SA2's points are the M seeds; the paper's 2048 cost ~3 s a frame on CPU (issue 14)
    sa_radii: list = dataclasses.field(default_factory=lambda: [0.2, 0.4, 0.8, 1.2])  # m (paper)
    sa_radius_scale: float = 1.5          # radii x 1.5 = 0.3..1.8 m for the 0.2 m anchor grid (ours, see models/uvpm.py)
    sa_nsamples: list = dataclasses.field(default_factory=lambda: [16, 16, 16, 16])  # ours (VoteNet 64, 32, 16, 16; speed)
    sa_mlp: list = dataclasses.field(default_factory=lambda: [64, 64, 128])  # each SA MLP (paper)
    fp_mlps: list = dataclasses.field(default_factory=lambda: [[128, 128], [256, 256]])  # (paper)
    num_seeds: int = 256                  # M seed anchors = sa_npoints[1] (paper 2048; speed, ours)
    vote_mlp: list = dataclasses.field(default_factory=lambda: [256, 256])  # VoteNet voting MLP
    num_clusters: int = 64                # K vote clusters (ours; ~5 cars a frame, NMS keeps fewer)
    cluster_radius: float = 1.0           # m, vote grouping radius (ours; VoteNet 0.3 m indoors)
    cluster_nsample: int = 16             # votes per cluster (VoteNet)
    cluster_mlp: list = dataclasses.field(default_factory=lambda: [128, 128, 128])  # VoteNet
    head_mlp: list = dataclasses.field(default_factory=lambda: [128, 128])  # VoteNet proposal head
    rotation_bins: int = 16               # 16 bins over [-pi, pi) (VS3D)
    chunk_size: int = 256                 # queries per ball-query / 3-NN distance block (memory, ours)
    learning_rate: float = 1e-3           # Adam (VoteNet)
    batch_size: int = 4                   # frames per step (ours; VoteNet 8)
    epochs: int = 20                      # ours (short CPU self-training)
    objectness_threshold: float = -1.0    # keep clusters above; < 0 = the value calibrated on the training
    # ^ frames (label-free, `uvpm_trainer.calibrate_objectness`), stored beside the model (uvpm.calibration.json)
    objectness_quantile: float = 0.1      # calibration: keep 90% of the training clusters near a pseudo target (ours)
    candidates: str = "anchors"           # UPM's aligned boxes re-ranked by the vote evidence (raw AP >= UPM's,
    # ^ fifteenth session); "clusters+seeds": boxes at the vote clusters and every seed's vote (the default until
    # ^ then); "clusters": the clusters only (ours, issue 14, docs/results.md)
    evidence_radius: float = 1.0          # m; "anchors" candidates: a box's evidence = best vote within (ours)
    vote_scale: float = 4.0               # score's vote support 1 - exp(-votes / 4) (ours, issue 14)
    rotation_source: str = "geometric"    # initial yaw of the voted centres before rotate-and-align: "geometric"
    # ^ (UPM's GeometricRotation, measured better, issue 14) or "head" (the network's rotation bins)
    face_retry_fit: float = 0.0           # > 0: boxes with face fit below it are re-aligned a quarter turn on,
    # ^ the better (D_c x fit) kept (ours, issue 14; off: +-2 cars on three frame sets, docs/results.md)
    positive_distance: float = 1.0        # m; seeds within this of a pseudo target centre vote for it
    near_distance: float = 1.0            # m; cluster within -> objectness positive (VoteNet 0.3 indoors)
    far_distance: float = 2.0             # m; cluster beyond -> negative, between: ignored (VoteNet 0.6)
    max_targets: int = 64                 # pseudo targets per frame (padded); VS3D's 64 positives
    teacher_threshold: float = 0.7        # teacher score s > 0.7 = confident car (VS3D positives)
    standalone_density: float = 0.3       # no teacher: UPM proposals with D_c >= 0.3 are targets (ours)
    teacher_min_density: float = 0.3      # teacher mode: targets also need D_c >= 0.3 (precision 0.58 -> 0.76, issue 14)
    ignore_low: float = 0.4               # teacher mode: proposals with s >= 0.4 that are not targets are ignored (no
    # ^ objectness / vote-score loss near them), not negatives: VS3D's ambiguous band 0.4-0.7; 1.0 = off (ours, issue 14:
    # ^ 62% of the near cars of 40 train frames lay > 2 m from every target, 46 of their 68 proposals at s 0.4-0.7)
    score_mu: float = 0.70                # objectness target = rectified teacher score (VS3D mu)
    score_sigma: float = 0.15             # (VS3D sigma)
    vote_weight: float = 1.0              # VoteNet loss weights: vote 1, objectness 0.5, box 1
    objectness_weight: float = 0.5
    center_weight: float = 1.0
    rotation_weight: float = 1.0          # ours (VoteNet's heading-class weight inside box loss is 1)
    seed_score_weight: float = 0.5        # the 4th voting channel's BCE (ours, like objectness)
    rotation_variance: float = 0.1        # soft target exp(-d^2 / (2 * 0.1)) (ours; VS3D's rot_to_prob: exp(-d^2 / 0.1))
    shuffle_buffer: int = 64              # tf.data frames shuffle buffer (ours)
    model_path: str = ""                  # trained uvpm.keras (tools/train_uvpm.py) for --module uvpm


@dataclasses.dataclass
class TeacherConfig:
    architecture: str = "vgg16"           # "vgg16" (WSPCT3D) or "vs3d" (VS3D's own teacher)
    crop_size: int = 64                   # 64 x 64 crops (VS3D)
    viewpoint_bins: int = 16              # bins over [-pi, pi) in steps of pi/8 (VS3D)
    viewpoint_variance: float = 0.1       # soft target exp(-d^2 / (2 * 0.1)) (ours; VS3D teacher/trainer.py: exp(-d^2 / 0.1))
    imagenet_weights: str = ""            # local notop .h5; "" = random init (never downloads)
    learning_rate: float = 2e-5           # Adam; VS3D 1e-5 over 160k steps, 2e-5 for few epochs (1e-4 diverges)
    batch_size: int = 64
    epochs: int = 10
    dropout: float = 0.5                  # after each hidden FC (VGG's; VS3D's teacher has none: ours there)
    viewpoint_loss: str = "categorical"   # "categorical" CE (ours) or "vs3d" (mean element-wise BCE over cars)
    class_loss_weight: float = 0.5        # VS3D teacher loss: rot + 0.5 cls + full
    full_loss_weight: float = 1.0         # (VS3D)
    viewpoint_loss_weight: float = 1.0    # (VS3D)
    val_fraction: float = 0.1             # held-out share of the crops when no val folder (ours)
    early_stopping_patience: int = 5      # epochs without val-loss gain (ours)
    flip_prob: float = 0.5                # horizontal flip, azimuth -> pi - azimuth (VS3D)
    brightness_delta: float = 32.0        # additive brightness jitter, 0..255 scale (ours; VS3D jittered too)
    scale_jitter: float = 0.15            # zoom in by up to 15 % (ours; VS3D cropped random margins)


@dataclasses.dataclass
class StudentConfig:
    variant: int = 5                      # 0 = VS3D student, 1..5 = WSPCT3D Table 1/2 rows
    proposals: str = "uvpm"               # "upm" or "uvpm" (DESIGN.md section 8)
    backbone: str = "resnet50"            # "resnet50" or "resnet53"
    num_sa_blocks: int = 4                # N in {0, 2, 4}
    crop_size: int = 128                  # per-proposal XYZ-map crop (paper); tests use smaller
    attention_heads: int = 1              # paper: one head
    attention_dropout: float = 0.5        # paper
    ffn_filters: int = 4                  # paper: 1x1 Conv1D to 4 filters and back
    sa_channels: int = 64                 # channels entering the SA / Conv2D blocks (ours)
    fc_units: int = 256                   # two FC layers per head (VS3D)
    rotation_bins: int = 16
    mask_size: int = 32                   # per-proposal foreground mask side (VS3D)
    sa_grid: int = 16                     # SA blocks attend over sa_grid^2 positions (ours: 256 at crop 128)
    map_filters: list = dataclasses.field(default_factory=lambda: [32, 64, 128])
    # ^ light map backbone of variants 1-5: two 3x3 convs per stage, pool (1, 2) between (ours, VS3D-like)
    map_groups: int = 4                   # group norm groups in the map backbones (VS3D)
    vs3d_crop_size: int = 32              # variant 0's per-proposal crop (VS3D: 32 x 32)
    vs3d_roi_size: int = 2                # variant 0's RoIAlign side (VS3D: 2 x 2)
    crop_impl: str = "crop_and_resize"    # RoIAlign kernel (DESIGN 6); "gather": same maths, TFLite-convertible
    fusion: str = "gap"                   # variants 1-5, branches -> FC heads: "gap" global average pooling (ours);
    # ^ "flatten": both branches flattened, as VS3D's student does (keeps where a feature lies in the crop)
    rotation_frame: str = "local"         # what the 16 rotation bins measure: "local", the teacher's local angle
    # ^ (KITTI alpha; ours: measured better than VS3D's at the demo's 400 steps, 3 seeds, docs/results.md);
    # ^ "rotation_y": the camera-frame yaw (VS3D: filt_image turns the teacher's local angle into rotation_y,
    # ^ the student's target and output)
    position_input: bool = False          # variants 1-5: the proposal's bottom centre (velodyne x, y, z / 20 m) joins
    # ^ the fused features before the FC heads (ours; False = the paper: the crop is centred on it, so the heads
    # ^ never see where a car stands, which on a street says much about which way it faces)
    map_roi: bool = True                  # variants 1-5: both branches read the map backbone's RoIAlign features
    # ^ (the paper, VS3D); False (ours, a probe): only the crop centred on the bottom centre, not the map's
    # ^ absolute coordinates, by which the heads can tell every training car apart
    crop_frame: str = "velodyne"          # variants 1-5: the centred crop's x, y in the sensor's axes (VS3D) or "ray"
    # ^ (ours, a probe): turned by minus the proposal's azimuth, x along the line of sight, so a car at one local
    # ^ angle gives the same crop values at every azimuth; "proposal" (ours, the canonical RoI frame of PointRCNN's
    # ^ second stage): x, y in the proposal's geometric axis pointed away from the sensor (UPM's GeometricRotation
    # ^ at the bottom centre, a new student input), the rotation bins predicted relative to that axis and turned
    # ^ back into rotation_frame inside the model
    proposal_axis: str = "box"            # crop_frame "proposal" only: its axis, modulo pi: "box" (the proposal box's
    # ^ own rotation_y, UPM's rotation alignment; 2.1 deg median off the val cars' axis, 15 at the 90th percentile)
    # ^ or "geometric" (GeometricRotation again at the box's bottom centre: 4.0 deg median, but a quarter turn
    # ^ off for about one val car in five; docs/results.md, twenty-fourth session)
    direction_cue: bool = False           # variants 1-5: the proposal's front / back cue (ours, a probe; off = the
    # ^ paper): 28 numbers of its returns along its geometric axis (where they and the cabin's lie, their profile,
    # ^ proposals/direction_cue.py; label-free, a new student input) join the fused features before the FC heads
    cue_points: str = "lidar"             # the cue's returns: "lidar" (the frame's velodyne points; a linear probe
    # ^ told 78-85% of unseen cars' front from back on them, three seeds) or "map" (the XYZ map's cells, 73-79%)
    cue_head: bool = False                # with crop_frame "proposal" and direction_cue (ours, a probe): the front /
    # ^ back about the axis decided by a linear logit of the cue alone, the crop's features deciding only the axis
    # ^ and its residual (models/student_layers.CueDirection), so the direction cannot come from memorised cars
    rotation_dropout: float = 0.0         # variants 1-5: dropout before each layer of the rotation head, training only
    # ^ (ours, a probe; 0 = the paper): against a head that memorises the training cars' headings


@dataclasses.dataclass
class DistillConfig:
    score_mu: float = 0.70                # rectification centre (VS3D)
    score_sigma: float = 0.15             # rectification width (VS3D)
    ambiguous_low: float = 0.4            # sampled negatives: teacher < 0.4 (VS3D neg_thres; VS3D thresholds
    ambiguous_high: float = 0.7           # the class probability, we min(class, full)); positives > 0.7 (VS3D)
    class_weight: float = 1.0             # VS3D loss weights 1 / 5 / 2
    rotation_weight: float = 5.0          # (VS3D); the demo trains 25 (ours, DemoSize.student_rotation_weight)
    mask_weight: float = 2.0
    direction_weight: float = 1.0         # students with student.cue_head only (ours): its direction logit's own
    # ^ loss, BCE against the teacher's front / back about the proposal's axis, x s' (0 = the folded bins' share alone)
    rotation_target: str = "teacher"      # "teacher" (VS3D): the teacher's viewpoint; "axis" (ours; students with
    # ^ crop_frame "proposal"): the proposal's axis (student.proposal_axis) pointed to the teacher's side of it, so
    # ^ the student learns the teacher's front / back, not its axis error (13-16 deg median against the box's 3)
    l2: float = 1e-5                      # x sum(w^2) / 2 over all student variables (VS3D tf.nn.l2_loss)
    rotation_loss: str = "vs3d"           # "vs3d": mean over bins of element-wise BCE vs exp(-d^2 / var), x s'
    # ^ (VS3D build_loss); "categorical": summed CE vs exp(-d^2 / (2 var)) (ours before issue 13, ~12x heavier)
    rotation_variance: float = 0.1        # var of the soft rotation target (VS3D rot_to_prob)
    train_anchors: str = "all"            # "all": every UPM anchor > 0.9, unaligned, sampled per step (VS3D);
    # ^ "proposals": the cached aligned, de-duplicated training proposals (ours before issue 13)
    teacher_stages: int = 2               # "all" anchors: teacher on the 1.5x2.5x2.5 cube at yaw 0, then on the
    # ^ car box at its yaw, whose class/full/viewpoint are the targets (VS3D filt_image); 1 = first crop only (ours, half the cost)
    max_anchors: int = 1024               # at most 1024 anchors > 0.9 per frame (VS3D random_keep 1024)
    num_positives: int = 64               # teacher > 0.7 (VS3D: 128 // 2)
    num_negatives: int = 64               # teacher < 0.4 (VS3D: 128 // 2)
    student_batch: str = "compact"        # "compact": the student's batch is the drawn anchors, each once (VS3D's
    # ^ balanced set, a varying count); "fixed" (ours): repeated to batch_frames x (P + N) slots, one shape for XLA
    # ^ (performance.jit_compile sets it, precision.resolve_for_xla); the losses and BatchNorm see the same anchors
    crop_jitter: float = 0.0              # training crops shifted / scaled by up to +-this share of their size
    # ^ (ours; 0 = VS3D: fixed crops; measured in docs/results.md, issue 13, eighth session)
    mirror_augment: float = 0.0           # share of training frames the student sees mirrored (map columns
    # ^ reversed, lateral y negated, boxes and mask mirrored, rotation target pi - a; ours; 0 = VS3D: never)
    world_rotation: float = 0.0           # rad: each training frame's scene turned about the velodyne z axis by
    # ^ U(-this, this), in whole map columns (cells shifted, x / y turned; the local angle unchanged; ours, the
    # ^ map-view form of the global-rotation augmentation of LiDAR detectors; 0 = VS3D: never)
    learning_rate: float = 1e-4           # Adam (VS3D)
    decay_rate: float = 0.2               # x0.2 ... (VS3D)
    decay_steps: int = 120000             # ... per 120k steps (VS3D)
    steps: int = 160000                   # VS3D trained 160k steps
    batch_frames: int = 1                 # frames per step
    eval_every_epochs: int = 1            # KITTI val AP every N epochs (0 = never; needs label_2)
    steps_per_epoch: int = 1000
    lr_staircase: bool = False            # continuous decay (VS3D exponential_decay staircase=False)
    lr_schedule: str = "exponential"      # "exponential": VS3D's decay above; "cosine": from learning_rate to 0
    # ^ over the run's steps (ours, for short runs: the last steps move the weights less)
    ema_momentum: float = 0.0             # > 0: the saved student is the moving average of its weights
    # ^ (Keras' optimizer EMA, ours; 0 = VS3D: the last weights)
    teacher_mode: str = "cached"          # "cached": teacher outputs precomputed once (frozen); "online"
    teacher_batch: int = 64               # crops per teacher forward when precomputing (memory only)
    teacher_flip: bool = False            # teacher outputs averaged over each crop and its mirror image, viewpoint
    # ^ bins mirrored (ours, models.teacher.teacher_forward; False = VS3D: one look a crop)
    student_flip: bool = False            # test-time student outputs averaged over the XYZ map and its mirror (map
    # ^ columns reversed, lateral y negated, rotation bins mirrored; ours, inference.detector.mirror_student_inputs;
    # ^ False = VS3D: one look)
    shuffle_buffer: int = 256             # frames in the tf.data shuffle buffer (seeded by cfg.seed)
    detect_anchors: str = "all"           # "all": student on every anchor > 0.8, image NMS (0.3, 128) by its
    # ^ score, then point alignment of the survivors (VS3D main.py); "proposals": the cached test proposals,
    # ^ pre-pruned by votes x D_c x fit (ours, faster)
    detect_rotation: str = "student"      # detection yaw: "student" (VS3D), "snapped", "geometric", "proposal"
    rotation_decode: str = "mean"         # student yaw from its bins: "mean" (VS3D prob_to_rot, circular mean) or
    # ^ "axial" (ours: axis from the doubled angles, direction by the larger half; front / back bimodal students)
    snap_directions: int = 2              # "snapped": geometric yaw + k * 2pi/n, k < n (2 = heading only, 4 = every face; ours, measured)
    snap_reference: str = "auto"          # "snapped" around: "proposal" (its yaw), "points" (geometric, recomputed); auto: UPM proposal, UVPM points (ours)


@dataclasses.dataclass
class EvalConfig:
    iou_thresholds: list = dataclasses.field(default_factory=lambda: [0.3, 0.5])  # paper, Car
    metrics: list = dataclasses.field(default_factory=lambda: ["R11", "R40"])    # R11 like-for-like
    classes: list = dataclasses.field(default_factory=lambda: ["Car"])
    kinds: list = dataclasses.field(default_factory=lambda: ["bbox", "bev", "3d", "aos"])  # devkit's four
    every_n_epochs: int = 1               # KittiEvalCallback period during training (ours)


@dataclasses.dataclass
class SyntheticConfig:
    frames: int = 40                      # frames written by make_synthetic when not given
    val_fraction: float = 0.5             # ~KITTI's 3712 / 3769 train / val ratio
    seed: int = 0
    image_width: int = 1242               # KITTI image size
    image_height: int = 375
    # --- LiDAR: Velodyne HDL-64E (KITTI's sensor, datasheet values)
    num_beams: int = 64                   # HDL-64E
    azimuth_step_deg: float = 0.17        # 10 Hz spin: ~0.17 deg -> 2118 columns
    vertical_fov: list = dataclasses.field(default_factory=lambda: [2.0, -24.9])  # deg (HDL-64E)
    upper_block_bottom_deg: float = -8.33  # upper block: 32 lasers +2 .. -8.33 deg (HDL-64E)
    lower_block_top_deg: float = -8.83    # lower block: 32 lasers -8.83 .. -24.9 deg (HDL-64E)
    max_range: float = 120.0              # m, HDL-64E datasheet
    min_range: float = 2.5                # m, returns from the ego car's roof are discarded (ours)
    range_noise: float = 0.02             # m, 2 cm (HDL-64E datasheet accuracy)
    dropout: float = 0.05                 # random ray drop-outs (ours)
    glass_dropout: float = 0.6            # extra drop-out on car windows: glass returns little (ours)
    foliage_dropout: float = 0.35         # extra drop-out on tree crowns: leaves return partly (ours)
    reflectance_noise: float = 0.03       # std of per-point reflectance noise (ours)
    sensor_height: float = 1.73           # m (KITTI mount)
    # --- road
    max_road_tilt_deg: float = 0.5        # per axis (pitch, roll): <= ~0.7 deg overall (ours: KITTI roads are near level)
    max_road_offset: float = 0.05         # m, random road height offset under the sensor (ours)
    max_street_yaw_deg: float = 10.0      # street direction vs the ego heading, +- (ours: gentle bends)
    lane_width: float = 3.5               # m, typical urban lane
    parking_width: float = 2.3            # m, parked-car strip beside the outer lanes
    lanes_left: list = dataclasses.field(default_factory=lambda: [1, 2])   # lanes left of the ego lane
    lanes_right: list = dataclasses.field(default_factory=lambda: [0, 1])  # lanes right of the ego lane
    sidewalk_width: list = dataclasses.field(default_factory=lambda: [2.0, 4.0])  # m
    wall_fraction: float = 0.2            # share of street sides with a low wall before the buildings
    building_length: list = dataclasses.field(default_factory=lambda: [6.0, 25.0])  # m along the street
    building_depth: list = dataclasses.field(default_factory=lambda: [8.0, 15.0])   # m
    building_height: list = dataclasses.field(default_factory=lambda: [4.0, 16.0])  # m
    building_setback: list = dataclasses.field(default_factory=lambda: [0.0, 3.0])  # m behind the sidewalk
    pole_height: list = dataclasses.field(default_factory=lambda: [3.5, 7.0])       # m
    furniture_z_range: list = dataclasses.field(default_factory=lambda: [-40.0, 80.0])  # m, poles/clutter/trees
    # --- objects per frame, [min, max] inclusive
    cars_per_frame: list = dataclasses.field(default_factory=lambda: [4, 12])
    vans_per_frame: list = dataclasses.field(default_factory=lambda: [0, 2])
    pedestrians_per_frame: list = dataclasses.field(default_factory=lambda: [0, 4])
    cyclists_per_frame: list = dataclasses.field(default_factory=lambda: [0, 2])
    poles_per_frame: list = dataclasses.field(default_factory=lambda: [2, 8])
    clutter_per_frame: list = dataclasses.field(default_factory=lambda: [2, 8])
    trees_per_frame: list = dataclasses.field(default_factory=lambda: [0, 10])
    # --- sizes h, w, l (m): KITTI training-set means and spreads
    car_size_mean: list = dataclasses.field(default_factory=lambda: [1.53, 1.63, 3.88])
    car_size_std: list = dataclasses.field(default_factory=lambda: [0.1, 0.1, 0.4])
    van_size_mean: list = dataclasses.field(default_factory=lambda: [2.21, 1.90, 5.08])
    van_size_std: list = dataclasses.field(default_factory=lambda: [0.15, 0.1, 0.4])
    car_cabin_setback: list = dataclasses.field(default_factory=lambda: [0.0, 0.12])  # cabin centre behind
    # ^ the body centre, fractions of the length [min, max] (ours): the only front / back cue of the car's shape
    pedestrian_size_mean: list = dataclasses.field(default_factory=lambda: [1.76, 0.66, 0.84])
    pedestrian_size_std: list = dataclasses.field(default_factory=lambda: [0.1, 0.08, 0.15])
    cyclist_size_mean: list = dataclasses.field(default_factory=lambda: [1.74, 0.60, 1.76])
    cyclist_size_std: list = dataclasses.field(default_factory=lambda: [0.08, 0.08, 0.12])
    # --- placement
    min_distance: float = 5.0             # m, objects ahead placed 5..60 m away (ours)
    max_distance: float = 60.0
    behind_fraction: float = 0.2          # share of cars placed behind the ego car (unlabelled)
    behind_max_distance: float = 40.0     # m, how far behind
    random_yaw_fraction: float = 0.15     # share of cars at a uniformly random yaw
    driving_fraction: float = 0.4         # share of cars driving in lanes; the rest park
    parked_forward_fraction: float = 0.7  # parked cars facing the ego direction
    person_max_distance: float = 45.0     # m, pedestrians and cyclists placed up to here
    crossing_fraction: float = 0.2        # pedestrians on the road instead of a sidewalk
    # --- labels (KITTI conventions)
    dontcare_max_height_px: float = 20.0  # 2D box shorter than this ...
    dontcare_max_points: int = 30         # ... and fewer LiDAR returns -> DontCare
    min_visible_fraction: float = 0.05    # objects less visible in the image are not labelled
    label_margin: float = 0.05            # m, object surfaces sit this far inside the label box (ours)
    occlusion_levels: list = dataclasses.field(default_factory=lambda: [0.15, 0.5])
    # ^ occluded pixel fraction below [0] -> 0 (visible), below [1] -> 1 (partly), else 2
    # --- camera
    image_noise: float = 3.0              # grey levels, sensor noise std (ours)
    write_planes: bool = False            # also write training/planes/ (AVOD format) ground truth


@dataclasses.dataclass
class PerformanceConfig:
    # Speed options of the student's training (training/precision.py, training/train_cache.py; ours).
    precision: str = "float32"            # "float32" | "mixed_float16" (loss-scaled Adam) | "mixed_bfloat16"
    jit_compile: bool = False             # XLA for the whole train step
    steps_per_execution: int = 1          # optimizer steps per compiled call
    train_cache: str = "memory"           # input pipeline: "memory" (frames loaded once, held in RAM) |
    # ^ "tfrecord" (streamed from TRAIN_CACHE shards, for sets larger than memory) | "files" (per-frame npz reads)
    read_parallelism: int = 4             # TFRecord shards read at once / parallel map calls
    prefetch_batches: int = 4             # batches prepared ahead of the train step
    # TF's op determinism and one inter-op thread in the UVPM and student trainers, the demo and the benchmark
    # (training/seeding.py; ours): UVPM's and the student's training repeat to the bit on one CPU.
    deterministic: bool = False


@dataclasses.dataclass
class Config:
    name: str = "base"
    seed: int = 0                         # every run's randomness comes from here
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    xyz_map: XYZMapConfig = dataclasses.field(default_factory=XYZMapConfig)
    plane: PlaneConfig = dataclasses.field(default_factory=PlaneConfig)
    upm: UPMConfig = dataclasses.field(default_factory=UPMConfig)
    uvpm: UVPMConfig = dataclasses.field(default_factory=UVPMConfig)
    teacher: TeacherConfig = dataclasses.field(default_factory=TeacherConfig)
    student: StudentConfig = dataclasses.field(default_factory=StudentConfig)
    distill: DistillConfig = dataclasses.field(default_factory=DistillConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)
    synthetic: SyntheticConfig = dataclasses.field(default_factory=SyntheticConfig)
    performance: PerformanceConfig = dataclasses.field(default_factory=PerformanceConfig)

    def validate(self, source: str = "<config>") -> "Config":
        """Cross-field checks that types alone cannot express."""
        from wspct3d_tf.variants import VARIANTS

        s = self.student
        if s.variant not in VARIANTS:
            raise ConfigError(f"{source}: student.variant: unknown variant {s.variant!r}; "
                              f"known: {sorted(VARIANTS)}")
        if s.proposals not in ("upm", "uvpm"):
            raise ConfigError(f"{source}: student.proposals must be 'upm' or 'uvpm', got {s.proposals!r}")
        if s.backbone not in ("resnet50", "resnet53", "vs3d"):
            raise ConfigError(f"{source}: student.backbone must be resnet50, resnet53 or vs3d, "
                              f"got {s.backbone!r}")
        if s.num_sa_blocks not in (0, 2, 4):
            raise ConfigError(f"{source}: student.num_sa_blocks must be 0, 2 or 4, got {s.num_sa_blocks}")
        if s.fusion not in ("gap", "flatten"):
            raise ConfigError(f"{source}: student.fusion must be one of ['gap', 'flatten'], got {s.fusion!r}")
        if s.crop_frame not in CROP_FRAMES:
            raise ConfigError(f"{source}: student.crop_frame must be one of {list(CROP_FRAMES)}, got {s.crop_frame!r}")
        if s.crop_frame != "velodyne" and s.backbone == "vs3d":
            raise ConfigError(f"{source}: student.crop_frame {s.crop_frame!r} is for variants 1-5; VS3D's student "
                              "(variant 0) keeps the velodyne axes")
        if not s.map_roi and s.backbone == "vs3d":
            raise ConfigError(f"{source}: student.map_roi false is for variants 1-5; VS3D's student (variant 0) "
                              "always reads its map features")
        if s.proposal_axis not in PROPOSAL_AXES:
            raise ConfigError(f"{source}: student.proposal_axis must be one of {list(PROPOSAL_AXES)}, "
                              f"got {s.proposal_axis!r}")
        if s.direction_cue and s.backbone == "vs3d":
            raise ConfigError(f"{source}: student.direction_cue is for variants 1-5; VS3D's student (variant 0) "
                              "has no cue input")
        if s.cue_points not in CUE_POINTS:
            raise ConfigError(f"{source}: student.cue_points must be one of {list(CUE_POINTS)}, got {s.cue_points!r}")
        if s.cue_head and not (s.direction_cue and s.crop_frame == "proposal"):
            raise ConfigError(f"{source}: student.cue_head needs student.direction_cue true and student.crop_frame "
                              f"'proposal' (the head decides front / back about the proposal's axis from the cue)")
        if s.position_input and s.backbone == "vs3d":
            raise ConfigError(f"{source}: student.position_input is for variants 1-5; VS3D's student (variant 0) "
                              "has no position input")
        if not 0.0 <= s.rotation_dropout < 1.0:
            raise ConfigError(f"{source}: student.rotation_dropout must be in [0, 1), got {s.rotation_dropout!r}")
        if s.rotation_dropout and s.backbone == "vs3d":
            raise ConfigError(f"{source}: student.rotation_dropout is for variants 1-5; VS3D's student (variant 0) "
                              "has no such option")
        if s.rotation_frame not in ROTATION_FRAMES:
            raise ConfigError(f"{source}: student.rotation_frame must be one of {list(ROTATION_FRAMES)}, "
                              f"got {s.rotation_frame!r}")
        if self.teacher.architecture not in ("vgg16", "vs3d"):
            raise ConfigError(f"{source}: teacher.architecture must be 'vgg16' or 'vs3d', "
                              f"got {self.teacher.architecture!r}")
        unknown_ch = set(self.xyz_map.channels) - {"x", "y", "z", "range", "reflectance", "height"}
        if unknown_ch:
            raise ConfigError(f"{source}: xyz_map.channels: unknown channel(s) {sorted(unknown_ch)}")
        d = self.distill
        for key, value, allowed in (("rotation_loss", d.rotation_loss, ("vs3d", "categorical")),
                                    ("lr_schedule", d.lr_schedule, LR_SCHEDULES),
                                    ("train_anchors", d.train_anchors, ("all", "proposals")),
                                    ("detect_anchors", d.detect_anchors, ("all", "proposals")),
                                    ("rotation_decode", d.rotation_decode, ("mean", "axial")),
                                    ("student_batch", d.student_batch, ("compact", "fixed"))):
            if value not in allowed:
                raise ConfigError(f"{source}: distill.{key} must be one of {list(allowed)}, got {value!r}")
        for key, value, allowed in (("candidates", self.uvpm.candidates, ("clusters", "clusters+seeds", "anchors")),
                                    ("rotation_source", self.uvpm.rotation_source, ("geometric", "head"))):
            if value not in allowed:
                raise ConfigError(f"{source}: uvpm.{key} must be one of {list(allowed)}, got {value!r}")
        if (s.crop_frame == "proposal" and s.proposal_axis == "box" and s.proposals == "upm"
                and "all" in (d.train_anchors, d.detect_anchors)):
            raise ConfigError(f"{source}: student.proposal_axis 'box' needs boxes with a yaw, and VS3D's anchors "
                              "(distill.train_anchors / detect_anchors 'all', UPM) are unaligned at yaw 0: set "
                              "student.proposal_axis geometric, or both anchor settings to 'proposals'")
        if d.teacher_stages not in (1, 2):
            raise ConfigError(f"{source}: distill.teacher_stages must be 1 or 2, got {d.teacher_stages}")
        if not 0.0 <= float(d.mirror_augment) <= 1.0:
            raise ConfigError(f"{source}: distill.mirror_augment must be in [0, 1], got {d.mirror_augment}")
        if not 0.0 <= float(d.world_rotation) < math.pi / 2:
            raise ConfigError(f"{source}: distill.world_rotation must be in [0, pi/2) rad, got {d.world_rotation}")
        if d.rotation_target not in ROTATION_TARGETS:
            raise ConfigError(f"{source}: distill.rotation_target must be one of {list(ROTATION_TARGETS)}, "
                              f"got {d.rotation_target!r}")
        if d.rotation_target == "axis" and s.crop_frame != "proposal":
            raise ConfigError(f"{source}: distill.rotation_target 'axis' needs student.crop_frame 'proposal' (the "
                              "student's proposal axes)")
        for key in ("class_weight", "rotation_weight", "mask_weight", "direction_weight"):
            if not float(getattr(d, key)) >= 0.0:  # `not >=` also catches NaN
                raise ConfigError(f"{source}: distill.{key} must be >= 0, got {getattr(d, key)}")
        if not 0.0 <= float(d.crop_jitter) < 0.5:
            raise ConfigError(f"{source}: distill.crop_jitter must be in [0, 0.5), got {d.crop_jitter}")
        if not 0.0 <= float(d.ema_momentum) < 1.0:
            raise ConfigError(f"{source}: distill.ema_momentum must be in [0, 1), got {d.ema_momentum}")
        # sizes and counts a run cannot work with (a 0-step run would still train one step)
        positive = {"student.crop_size": s.crop_size, "student.mask_size": s.mask_size,
                    "student.sa_grid": s.sa_grid, "student.rotation_bins": s.rotation_bins,
                    "student.fc_units": s.fc_units, "xyz_map.height": self.xyz_map.height,
                    "xyz_map.width": self.xyz_map.width, "distill.steps": self.distill.steps,
                    "distill.steps_per_epoch": self.distill.steps_per_epoch,
                    "distill.batch_frames": self.distill.batch_frames,
                    "distill.max_anchors": self.distill.max_anchors, "teacher.epochs": self.teacher.epochs,
                    "teacher.batch_size": self.teacher.batch_size, "teacher.crop_size": self.teacher.crop_size,
                    "uvpm.epochs": self.uvpm.epochs, "uvpm.batch_size": self.uvpm.batch_size}
        for key, value in positive.items():
            if value < 1:
                raise ConfigError(f"{source}: {key} must be >= 1, got {value}")
        if self.teacher.viewpoint_loss not in ("categorical", "vs3d"):
            raise ConfigError(f"{source}: teacher.viewpoint_loss must be categorical or vs3d, got "
                              f"{self.teacher.viewpoint_loss!r}")
        if not 0 <= self.teacher.val_fraction < 1:
            raise ConfigError(f"{source}: teacher.val_fraction must be in [0, 1), got {self.teacher.val_fraction}")
        bad_iou = [t for t in self.eval.iou_thresholds if not 0 < t <= 1]
        if bad_iou:
            raise ConfigError(f"{source}: eval.iou_thresholds must be in (0, 1], got {bad_iou}")
        p = self.performance
        if p.precision not in ("float32", "mixed_float16", "mixed_bfloat16"):
            raise ConfigError(f"{source}: performance.precision must be float32, mixed_float16 or "
                              f"mixed_bfloat16, got {p.precision!r}")
        if p.train_cache not in ("memory", "tfrecord", "files"):
            raise ConfigError(f"{source}: performance.train_cache must be memory, tfrecord or files, "
                              f"got {p.train_cache!r}")
        if p.steps_per_execution < 1 or p.read_parallelism < 1 or p.prefetch_batches < 1:
            raise ConfigError(f"{source}: performance.steps_per_execution, read_parallelism and "
                              "prefetch_batches must be >= 1")
        return self


# --------------------------------------------------------------------------- loading

class _ConfigLoader(yaml.SafeLoader):
    """YAML 1.1's SafeLoader, but reading `1e-5` as a float (YAML 1.2), not the string '1e-5'."""


_ConfigLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"""^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"""),
    list("-+0123456789."))


def load_yaml_text(text: str) -> Any:
    """YAML text as config values (`_ConfigLoader`): what config files and `--set` values go through."""
    return yaml.load(text, Loader=_ConfigLoader)


def _check_type(value: Any, tp: Any, key: str, source: str) -> Any:
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            try:
                return _check_type(value, arg, key, source)
            except ConfigError:
                continue
        raise ConfigError(f"{source}: {key}: value {value!r} does not match {tp}")
    if tp is type(None):
        if value is None:
            return None
        raise ConfigError(f"{source}: {key}: expected null, got {value!r}")
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{source}: {key}: expected a boolean, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{source}: {key}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise ConfigError(f"{source}: {key}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{source}: {key}: expected a string, got {value!r}")
    if tp is list or origin is list:
        if isinstance(value, (list, tuple)):
            return list(value)
        raise ConfigError(f"{source}: {key}: expected a list, got {value!r}")
    return value


def _merge_into(obj: Any, data: dict, source: str, prefix: str = "") -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix.rstrip('.') or 'top level'}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(type(obj))
    fields = {f.name for f in dataclasses.fields(obj)}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in fields:
            raise ConfigError(f"{source}: unknown key '{full}' (known: {', '.join(sorted(fields))})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            _merge_into(current, value, source, f"{full}.")
        else:
            setattr(obj, key, _check_type(value, hints[key], full, source))


def _load_yaml(path: Path) -> dict:
    try:
        data = load_yaml_text(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


def _apply_file(cfg: Config, path: Path, seen: tuple = ()) -> None:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: _base_ cycle")
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    data = _load_yaml(path)
    base = data.pop("_base_", None)
    if base is not None:
        _apply_file(cfg, (path.parent / base), seen + (path,))
    _merge_into(cfg, data, str(path))


def resolve_config_path(path_or_name: str | Path) -> Path:
    """A path as given, or a bare name looked up in the project's `configs/`."""
    p = Path(path_or_name)
    if p.is_file():
        return p
    for cand in (CONFIG_DIR / p, CONFIG_DIR / f"{p}.yaml"):
        if cand.is_file():
            return cand
    known = ", ".join(sorted(c.stem for c in CONFIG_DIR.glob("*.yaml")))
    if p.stem.startswith("variant"):
        from wspct3d_tf.variants import VARIANTS

        raise ConfigError(f"unknown variant config {path_or_name!r}; known variants: "
                          f"{', '.join(f'variant{v}' for v in sorted(VARIANTS))} (configs: {known})")
    raise ConfigError(f"config file not found: {path_or_name} (also looked in {CONFIG_DIR}; known: {known})")


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Load a config file (with its `_base_` chain) and optional dotted overrides.

    Args:
        path: YAML path or a name under `configs/` (e.g. "variant5"); None = defaults.
        overrides: {"student.crop_size": 32, ...} applied last.

    Raises:
        ConfigError: unknown key, wrong type, unknown variant, missing file.
    """
    cfg = Config()
    source = "<defaults>"
    if path is not None:
        p = resolve_config_path(path)
        _apply_file(cfg, p)
        source = str(p)
    if overrides:
        nested: dict = {}
        for dotted, value in overrides.items():
            node = nested
            *parents, leaf = dotted.split(".")
            for part in parents:
                node = node.setdefault(part, {})
            node[leaf] = value
        _merge_into(cfg, nested, "<overrides>")
    return cfg.validate(source)


def config_to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


def changed_keys(cfg: Config, saved: dict, sections=None, skip=()) -> list[tuple[str, Any, Any]]:
    """(dotted key, saved value, value in `cfg`) for each key of `sections` (default: every section and
    top-level value) that differs from a saved config dict; keys the saved dict lacks (written by an
    older version) are not counted, nor the dotted keys in `skip`."""
    now = config_to_dict(cfg)
    out = []
    for section in sections or list(now):
        new, old = now[section], saved.get(section)
        if not isinstance(new, dict):
            if section in saved and old != new and section not in skip:
                out.append((section, old, new))
            continue
        old = old or {}
        out += [(f"{section}.{k}", old[k], new[k]) for k in new
                if k in old and old[k] != new[k] and f"{section}.{k}" not in skip]
    return out


def save_config(cfg: Config, path: str | Path) -> None:
    """Write the resolved config (atomically) so a run folder says what it ran."""
    from wspct3d_tf.utils.io import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))


def options_of_ours(cfg: Config, keys=None) -> dict[str, Any]:
    """{dotted key: value} of the options of ours (`keys`, default `OPTIONS_OF_OURS`) that `cfg` sets
    away from the paper's / VS3D's value."""
    out = {}
    for key in keys or OPTIONS_OF_OURS:
        if key in _VARIANTS_1_5_ONLY and cfg.student.backbone == "vs3d":
            continue
        if key in _VS3D_TEACHER_ONLY and cfg.teacher.architecture != "vs3d":
            continue
        section, name = key.split(".")
        value = getattr(getattr(cfg, section), name)
        if value != OPTIONS_OF_OURS[key]:
            out[key] = value
    return out


def value_text(value: Any) -> str:
    """A config value as `--set KEY=VALUE` would take it (YAML: true, 0.0, local)."""
    return yaml.safe_dump(value, default_flow_style=True).splitlines()[0]


def format_options_of_ours(cfg: Config) -> str:
    """One line for a table: the options of ours a run sets, each with the paper's / VS3D's value."""
    ours = options_of_ours(cfg)
    if not ours:
        return "Options of ours: none (every listed option at the paper's / VS3D's value)."
    text = ", ".join(f"{k}={value_text(v)} (paper / VS3D: {value_text(OPTIONS_OF_OURS[k])})"
                     for k, v in ours.items())
    return f"Options of ours in this run: {text}."


def parse_override(text: str) -> tuple[str, Any]:
    """'student.crop_size=32' -> ('student.crop_size', 32) (value parsed as YAML)."""
    if "=" not in text:
        raise ConfigError(f"override {text!r} must look like key.sub=value")
    key, value = text.split("=", 1)
    return key.strip(), load_yaml_text(value)
