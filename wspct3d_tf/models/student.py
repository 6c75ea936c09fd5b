"""WSPCT3D's LiDAR student, variants 1-5 (DESIGN.md sections 6 and 8, paper "Student network").

Inputs (a dict; the names are fixed, distillation and export rely on them):
    "xyz_map":        [B, H, W, C] float32 front-view XYZ maps of B frames.
    "boxes":          [N, 4] float32 proposal boxes in the map, normalised (y1, x1, y2, x2)
                      (`tf.image.crop_and_resize` convention, `Proposals.map_boxes`).
    "box_indices":    [N] int32, frame of the batch each proposal belongs to.
    "bottom_centers": [N, 3] float32 proposal bottom centre, velodyne frame.
    "proposal_axes":  [N] float32, only in students with `crop_frame="proposal"`: the proposal's
                      length axis as a camera rotation_y, either sign (UPM's GeometricRotation at
                      the bottom centre; `student_feed` adds it where a student takes it).
    "direction_cues": [N, 28] float32, only in students with `direction_cue=True`: the proposal's
                      front / back cue (`proposals.direction_cue.proposal_cues`, label-free).

Outputs (a dict):
    "class_prob":      [N] car probability (softmax of "class_logits", channel 1).
    "rotation_prob":   [N, n] distribution over the n = 16 rotation bins.
    "rotation":        [N] circular mean over `geometry.angles.bin_centers(n)`, in the
                       student's `rotation_frame`: "local" (KITTI alpha, the teacher's
                       convention; the default) or "rotation_y" (the camera-frame yaw, VS3D);
                       `student_layers.student_rotation_frame` reads it.
    "mask_prob":       [N, m, m] per-cell foreground probability of the proposal's crop
                       (the crop resampled to m x m; m = mask_size, VS3D: 32).
    "class_logits":    [N, 2] (background, car) logits, for numerically stable losses.
    "rotation_logits": [N, n].
    "mask_logits":     [N, m, m, 2] (background, foreground) logits.
    "direction_logit": [N, 1], only in students with `cue_head=True`: the logit that the car faces
                       along its proposal's axis pointed away from the sensor (what `CueDirection`
                       reads; its own loss is `distill.direction_weight`).

Architecture (paper Fig. 2 a; what the paper leaves open is marked "ours"):
    map backbone   a light conv net over the whole map (`map_filters`, two 3x3
                   Conv2DBlocks with group norm per stage, max-pool (1, 2) between
                   stages, since the map is 8x wider than tall; ours, VS3D-like). Its
                   features feed both branches through RoIAlign.
    crop           ProposalCrop: crop_and_resize of the map to s x s (paper: 128),
                   minus the bottom centre on the x, y, z channels (VS3D).
    branch 1       (global) strided Conv2DBlocks bring the crop from s x s down to the
                   SA grid g x g (`sa_grid`, 16 at s = 128: attention over 256
                   positions, so memory stays bounded; ours); RoIAlign of the map
                   features at g x g is concatenated on channels and fused by a 1x1
                   Conv2DBlock to `sa_channels`. Then N SelfAttentionBlocks in series
                   side by side with N Conv2DBlocks (3x3, dilation 1) in series; the two
                   paths are concatenated. N = 0 (variant 3): no SA block and no
                   parallel conv blocks; branch 1 is the conv stem + RoIAlign fusion
                   only. The mask decoder up-samples branch 1 from g to m
                   (bilinear x2 + Conv2DBlock per step, a final resize when m / g is not
                   a power of two; ours: the mask is predicted at m directly instead
                   of at s and then resized) and a 1x1 conv gives 2-way logits.
    branch 2       (local) ResNet50 / ResNet53 on the crop -> [N, s/32, s/32, 2048];
                   RoIAlign of the map features at s/32, projected to 2048 channels by
                   a 1x1 conv, is added channel-wise (paper).
    fusion         `fusion="gap"`: global average pooling of both branches (ours);
                   "flatten": both flattened (VS3D's fusion, keeps the position of a
                   feature in the crop); concatenation; two FC
                   layers (`fc_units` then n) to the rotation bins and two (`fc_units`
                   then 2) to the class (paper: "two fully connected layers").
    position       `position_input=True` (ours, off = the paper): the proposal's bottom
                   centre / 20 m joins the concatenation, so the heads know where on the
                   street a car stands (the crops are centred on it).
    map RoI        `map_roi=False` (ours, a probe; True = the paper, VS3D): neither branch
                   reads the map backbone's RoIAlign features, which are computed from
                   the map's absolute coordinates (where each car is), so the heads see
                   only the crop centred on the proposal's bottom centre.
    crop frame     `crop_frame="ray"` (ours, a probe; "velodyne" = VS3D): the centred crop's
                   x, y turned by minus the proposal's azimuth (`ProposalCrop`). "proposal"
                   (ours; PointRCNN's canonical RoI frame): turned into the proposal's axis
                   pointed away from the sensor, and the rotation head predicts the heading
                   relative to that axis (a front / back question and a small residual at
                   every yaw), turned back into `rotation_frame` by `TurnBins`, so every
                   output keeps its meaning.
    cue            `direction_cue=True` (ours, a probe; off = the paper): the proposal's front /
                   back cue (where its returns and its cabin's lie along its geometric axis, and
                   their profile: 28 numbers) joins the fused features the FC heads read, as the
                   position does. `cue_head=True` (with "proposal" and the cue): the relative bins
                   folded half-turn symmetric and their front / back set by one linear logit of the
                   cue alone, standardised over the training proposals' cues (`CueStandardize`,
                   `CueDirection`), trained also by its own loss (`distill.direction_weight`).
    rotation dropout `rotation_dropout > 0` (ours, a probe; 0 = the paper): dropout before each layer of
                   the rotation head, in training only, against a head that memorises the training cars'
                   headings.
"""

from __future__ import annotations

import math

import keras

from wspct3d_tf.models.fast_conv import FastConv2D
from wspct3d_tf.models.resnet import ResNetBackbone
from wspct3d_tf.models.student_layers import (
    CircularMean,
    Conv2DBlock,
    ProposalCrop,
    RoIAlign,
    SelfAttentionBlock,
    SoftmaxChannel,
    CueDirection,
    CueStandardize,
    TurnBins,
    check_rotation_frame,
)

INPUT_NAMES = ("xyz_map", "boxes", "box_indices", "bottom_centers")
AXES_INPUT = "proposal_axes"  # the extra input of `crop_frame="proposal"` students
CUE_INPUT = "direction_cues"  # the extra input of `direction_cue=True` students
CUE_SIZE = 28  # proposals.direction_cue.CUE_SIZE (checked by a test; the model layer needs no numpy import)
CUE_GAIN = 16.0  # `cue_head`: the logit's gain (CueDirection), so 600 Adam steps at 3e-4 can move it by ~3
POSITION_SCALE = 1.0 / 20.0  # bottom centre metres -> the heads' input (`position_input`, ours): 1 at 20 m
FUSIONS = ("gap", "flatten")  # how both branches reach the FC heads (StudentNet `fusion`)
OUTPUT_NAMES = ("class_prob", "rotation_prob", "rotation", "mask_prob",
                "class_logits", "rotation_logits", "mask_logits")


def student_inputs(map_shape, proposal_axes: bool = False, direction_cues: bool = False) -> dict:
    """The four named `keras.Input`s every student takes, and `AXES_INPUT` / `CUE_INPUT` when asked
    (module docstring)."""
    h, w, c = (int(s) for s in map_shape)
    inputs = {
        "xyz_map": keras.Input(shape=(h, w, c), name="xyz_map", dtype="float32"),
        "boxes": keras.Input(shape=(4,), name="boxes", dtype="float32"),
        "box_indices": keras.Input(shape=(), name="box_indices", dtype="int32"),
        "bottom_centers": keras.Input(shape=(3,), name="bottom_centers", dtype="float32"),
    }
    if proposal_axes:
        inputs[AXES_INPUT] = keras.Input(shape=(), name=AXES_INPUT, dtype="float32")
    if direction_cues:
        inputs[CUE_INPUT] = keras.Input(shape=(CUE_SIZE,), name=CUE_INPUT, dtype="float32")
    return inputs


def _takes(student, name: str) -> bool:
    inputs = getattr(student, "input", None)
    return isinstance(inputs, dict) and name in inputs


def takes_proposal_axes(student) -> bool:
    """Whether a student (any model with dict inputs) takes `AXES_INPUT`."""
    return _takes(student, AXES_INPUT)


def takes_direction_cues(student) -> bool:
    """Whether a student (any model with dict inputs) takes `CUE_INPUT`."""
    return _takes(student, CUE_INPUT)


def student_feed(student, xyz_map, boxes, box_indices, bottom_centers, proposal_axes=None,
                 direction_cues=None) -> dict:
    """The input dict of `student`: the four common inputs, and the axes / cues when it takes them
    (a ValueError when it does and none are given)."""
    feed = {"xyz_map": xyz_map, "boxes": boxes, "box_indices": box_indices, "bottom_centers": bottom_centers}
    if takes_proposal_axes(student):
        if proposal_axes is None:
            raise ValueError("this student (crop_frame 'proposal') needs the proposals' axes (proposal_axes)")
        feed[AXES_INPUT] = proposal_axes
    if takes_direction_cues(student):
        if direction_cues is None:
            raise ValueError("this student (direction_cue) needs the proposals' cues (direction_cues)")
        feed[CUE_INPUT] = direction_cues
    return feed


def student_heads(fused, mask_logits, rotation_bins: int, fc_units, prefix: str = "", turn=None,
                  rotation_dropout: float = 0.0) -> dict:
    """Class / rotation / mask outputs shared by all students.

    Args:
        fused: [N, F] fused per-proposal features.
        mask_logits: [N, m, m, 2] mask logits.
        rotation_bins: n.
        fc_units: hidden widths of each FC head (list; the output layer comes after).
        prefix: layer name prefix.
        turn: None, or (bottom_centers, proposal_axes, rotation_frame, cue_logit): the head's bins measure
            the heading relative to the proposal's axis and are turned into `rotation_frame` (`TurnBins`);
            a cue_logit [N, 1] (not None) decides their front / back (`CueDirection`).
        rotation_dropout: dropout rate before each layer of the rotation head (ours; 0 = the paper: none),
            in training only; the class head is left alone.

    Returns:
        The output dict of the module docstring.
    """
    rot = cls = fused
    for k, units in enumerate(fc_units, start=1):
        if rotation_dropout:
            rot = keras.layers.Dropout(rotation_dropout, name=f"{prefix}rotation_dropout{k}")(rot)
        rot = keras.layers.Dense(units, activation="relu", name=f"{prefix}rotation_fc{k}")(rot)
        cls = keras.layers.Dense(units, activation="relu", name=f"{prefix}class_fc{k}")(cls)
    if rotation_dropout:
        rot = keras.layers.Dropout(rotation_dropout, name=f"{prefix}rotation_dropout{len(fc_units) + 1}")(rot)
    rotation_logits = keras.layers.Dense(rotation_bins, name=f"{prefix}rotation_logits")(rot)  # [N, n]
    class_logits = keras.layers.Dense(2, name=f"{prefix}class_logits")(cls)  # [N, 2]
    # Outputs in float32 whatever the dtype policy (training/precision.py): softmax and the
    # losses on them stay accurate under mixed precision.
    f32 = "float32"
    if turn is None:
        rotation_prob = keras.layers.Softmax(name="rotation_prob", dtype=f32)(rotation_logits)
    else:
        centers, axes, frame, cue_logit = turn
        relative = keras.layers.Softmax(name="relative_rotation_prob", dtype=f32)(rotation_logits)
        if cue_logit is not None:
            relative = CueDirection(int(rotation_bins), gain=CUE_GAIN, name="cue_fold", dtype=f32)([relative, cue_logit])
        rotation_prob = TurnBins(rotation_bins, frame, name="rotation_prob", dtype=f32)([relative, centers, axes])
        rotation_logits = TurnBins(rotation_bins, frame, log=True, name="rotation_log_prob", dtype=f32)(
            [relative, centers, axes])  # the turned bins' log: a logit of the same softmax
    return {
        "class_prob": SoftmaxChannel(1, name="class_prob", dtype=f32)(class_logits),  # [N]
        "rotation_prob": rotation_prob,  # [N, n]
        "rotation": CircularMean(rotation_bins, name="rotation", dtype=f32)(rotation_prob),  # [N]
        "mask_prob": SoftmaxChannel(1, name="mask_prob", dtype=f32)(mask_logits),  # [N, m, m]
        "class_logits": keras.layers.Identity(name="class_logits_out", dtype=f32)(class_logits),
        "rotation_logits": keras.layers.Identity(name="rotation_logits_out", dtype=f32)(rotation_logits),
        "mask_logits": keras.layers.Identity(name="mask_logits_out", dtype=f32)(mask_logits),
    }


def _log2_exact(ratio: int, what: str) -> int:
    k = int(round(math.log2(ratio))) if ratio >= 1 else -1
    if k < 0 or 2 ** k != ratio:
        raise ValueError(f"StudentNet: {what} must be a power of two >= 1, got {ratio}")
    return k


@keras.saving.register_keras_serializable(package="wspct3d")
class StudentNet(keras.Model):
    """The WSPCT3D student (variants 1-5); see the module docstring for inputs, outputs, layout.

    Args:
        map_shape: (H, W, C) of the XYZ map (VS3D: 64, 512, 5).
        backbone_depth: 50 (ResNet50) or 53 (ResNet53) for the local branch.
        num_sa_blocks: N in {0, 2, 4} SA blocks (and as many parallel Conv2D blocks).
        crop_size: s, per-proposal crop side (paper: 128); a multiple of 32.
        xyz_channels: map channels holding velodyne x, y, z (bottom centre subtracted);
            empty = none.
        sa_grid: g, side of the SA grid; s / g must be a power of two.
        sa_channels: D, channels entering the SA / Conv2D blocks.
        attention_heads, attention_dropout, ffn_filters: SelfAttentionBlock (paper: 1, 0.5, 4).
        map_filters: per-stage widths of the light map backbone.
        map_groups: group norm groups in the map backbone (VS3D: 4).
        fc_units: hidden width of the FC heads (VS3D: 256).
        rotation_bins: n (16).
        mask_size: m (VS3D: 32).
        crop_impl: "crop_and_resize" or "gather" (RoIAlign; "gather" converts to TFLite).
        rotation_frame: what the rotation bins measure, "rotation_y" (VS3D) or "local" (the
            teacher's local angle, the default, and what students saved before the frame was
            recorded were); recorded so that detectors read a saved student right.
        position_input, map_roi, crop_frame, direction_cue, cue_head, rotation_dropout: options of ours
            (module docstring; the paper: False, True, "velodyne", False, False, 0.0).
    """

    def __init__(self, map_shape=(64, 512, 5), backbone_depth: int = 50, num_sa_blocks: int = 4,
                 crop_size: int = 128, xyz_channels=(0, 1, 2), sa_grid: int = 16, sa_channels: int = 64,
                 attention_heads: int = 1, attention_dropout: float = 0.5, ffn_filters: int = 4,
                 map_filters=(32, 64, 128), map_groups: int = 4, fc_units: int = 256,
                 rotation_bins: int = 16, mask_size: int = 32, crop_impl: str = "crop_and_resize",
                 fusion: str = "gap", rotation_frame: str = "local", position_input: bool = False,
                 map_roi: bool = True, crop_frame: str = "velodyne", direction_cue: bool = False,
                 cue_head: bool = False, rotation_dropout: float = 0.0,
                 name: str = "student", **kwargs):
        map_shape = tuple(int(s) for s in map_shape)
        xyz_channels = tuple(int(c) for c in (xyz_channels or ()))
        map_filters = tuple(int(f) for f in map_filters)
        if num_sa_blocks not in (0, 2, 4):
            raise ValueError(f"StudentNet: num_sa_blocks must be 0, 2 or 4, got {num_sa_blocks}")
        if crop_size % 32:
            raise ValueError(f"StudentNet: crop_size must be a multiple of 32 (ResNet stride), got {crop_size}")
        if crop_size % sa_grid:
            raise ValueError(f"StudentNet: crop_size {crop_size} must be a multiple of sa_grid {sa_grid}")
        n_down = _log2_exact(crop_size // sa_grid, "crop_size / sa_grid")
        if not map_filters:
            raise ValueError("StudentNet: map_filters must not be empty")
        if fusion not in FUSIONS:
            raise ValueError(f"StudentNet: fusion must be one of {FUSIONS}, got {fusion!r}")

        check_rotation_frame(rotation_frame, "StudentNet")
        axes_in = crop_frame == "proposal"
        inputs = student_inputs(map_shape, proposal_axes=axes_in, direction_cues=direction_cue)
        xyz_map, boxes, box_indices = inputs["xyz_map"], inputs["boxes"], inputs["box_indices"]

        # Light map backbone over the whole map: [B, H, W, C] -> [B, H, W / 2^(S-1), F].
        feat = xyz_map
        for stage, filters in enumerate(map_filters if map_roi else (), start=1):
            if stage > 1:
                feat = keras.layers.MaxPooling2D((1, 2), name=f"map_stage{stage}_pool")(feat)
            for k in (1, 2):
                feat = Conv2DBlock(filters, norm="group", groups=map_groups, name=f"map_stage{stage}_conv{k}")(feat)

        crops = ProposalCrop(crop_size, xyz_channels, impl=crop_impl, frame=crop_frame, name="proposal_crop")(
            [xyz_map, boxes, box_indices, inputs["bottom_centers"]] + ([inputs[AXES_INPUT]] if axes_in else []))

        # Branch 1 (global): [N, s, s, C] -> [N, g, g, D] -> SA || Conv2D -> [N, g, g, 2D].
        x = crops
        for k in range(1, n_down + 1):
            x = Conv2DBlock(sa_channels, strides=2, name=f"global_down{k}")(x)
        if n_down == 0:
            x = Conv2DBlock(sa_channels, name="global_down0")(x)
        if map_roi:
            roi_global = RoIAlign(sa_grid, impl=crop_impl, name="global_roi_align")(
                [feat, boxes, box_indices])  # [N, g, g, F]
            x = keras.layers.Concatenate(name="global_roi_concat")([x, roi_global])
        x = Conv2DBlock(sa_channels, kernel_size=1, name="global_fuse")(x)  # [N, g, g, D]
        if num_sa_blocks:
            sa, conv = x, x
            for k in range(1, num_sa_blocks + 1):
                sa = SelfAttentionBlock(attention_heads, key_dim=sa_channels, dropout=attention_dropout,
                                        ffn_filters=ffn_filters, name=f"sa_block{k}")(sa)
                conv = Conv2DBlock(sa_channels, name=f"conv_block{k}")(conv)
            x = keras.layers.Concatenate(name="sa_conv_concat")([sa, conv])  # [N, g, g, 2D]
        global_feat = x

        # Mask decoder: g -> m.
        size, k = sa_grid, 0
        while size * 2 <= mask_size:
            k += 1
            x = keras.layers.UpSampling2D(2, interpolation="bilinear", name=f"mask_up{k}")(x)
            x = Conv2DBlock(sa_channels, name=f"mask_conv{k}")(x)
            size *= 2
        if size != mask_size:
            x = keras.layers.Resizing(mask_size, mask_size, interpolation="bilinear", name="mask_resize")(x)
        mask_logits = keras.layers.Conv2D(2, 1, name="mask_logits")(x)  # [N, m, m, 2]

        # Branch 2 (local): ResNet on the crop + projected RoIAlign features, added.
        local = ResNetBackbone(depth=backbone_depth, image_shape=(crop_size, crop_size, map_shape[2]),
                               name=f"resnet{backbone_depth}")(crops)  # [N, s/32, s/32, 2048]
        if map_roi:
            roi_local = RoIAlign(crop_size // 32, impl=crop_impl, name="local_roi_align")([feat, boxes, box_indices])
            # 1 x 1 conv as a matmul (FastConv2D): its input gradient was 3.6 % of a demo train step
            roi_local = FastConv2D(2048, 1, name="local_roi_proj")(roi_local)  # [N, s/32, s/32, 2048]
            local = keras.layers.Add(name="local_roi_add")([local, roi_local])

        # Fusion of both branches.
        if fusion == "gap":
            pooled = [keras.layers.GlobalAveragePooling2D(name="global_pool")(global_feat),  # [N, 2D] (D if N = 0)
                      keras.layers.GlobalAveragePooling2D(name="local_pool")(local)]  # [N, 2048]
        else:  # "flatten": keeps where in the crop a feature lies (front / back of a car; VS3D's fusion)
            pooled = [keras.layers.Flatten(name="global_flatten")(global_feat),  # [N, g * g * 2D]
                      keras.layers.Flatten(name="local_flatten")(local)]  # [N, (s/32)^2 * 2048]
        if position_input:  # where the car stands (ours): the crops are centred on it, so nothing else says
            pooled.append(keras.layers.Rescaling(POSITION_SCALE, name="position_scale")(inputs["bottom_centers"]))
        if direction_cue:  # front / back from where the returns and the cabin's lie along the axis (ours)
            pooled.append(inputs[CUE_INPUT])
        fused = keras.layers.Concatenate(name="branch_concat")(pooled)
        cue_logit = None
        if cue_head:  # front / back from the cue alone (ours): one linear logit
            if not (axes_in and direction_cue):
                raise ValueError("StudentNet: cue_head needs crop_frame 'proposal' and direction_cue")
            # zeros: no direction at the start (with the gain, a random start would be a confident guess)
            cue = CueStandardize(name="cue_standardize", dtype="float32")(inputs[CUE_INPUT])
            cue_logit = keras.layers.Dense(1, kernel_initializer="zeros", name="cue_direction", dtype="float32")(cue)
        turn = (inputs["bottom_centers"], inputs[AXES_INPUT], rotation_frame, cue_logit) if axes_in else None
        outputs = student_heads(fused, mask_logits, rotation_bins, [fc_units], turn=turn,
                                rotation_dropout=float(rotation_dropout))
        if cue_logit is not None:  # the direction's own logit, for its loss (distill.direction_weight)
            outputs["direction_logit"] = keras.layers.Rescaling(CUE_GAIN, name="direction_logit",
                                                                dtype="float32")(cue_logit)  # [N, 1]
        super().__init__(inputs=inputs, outputs=outputs, name=name, **kwargs)

        self.map_shape = map_shape
        self.backbone_depth = int(backbone_depth)
        self.num_sa_blocks = int(num_sa_blocks)
        self.crop_size = int(crop_size)
        self.xyz_channels = xyz_channels
        self.sa_grid = int(sa_grid)
        self.sa_channels = int(sa_channels)
        self.attention_heads = int(attention_heads)
        self.attention_dropout = float(attention_dropout)
        self.ffn_filters = int(ffn_filters)
        self.map_filters = map_filters
        self.map_groups = int(map_groups)
        self.fc_units = int(fc_units)
        self.rotation_bins = int(rotation_bins)
        self.mask_size = int(mask_size)
        self.crop_impl = crop_impl
        self.rotation_frame = rotation_frame
        self.fusion = fusion
        self.position_input = bool(position_input)
        self.map_roi = bool(map_roi)
        self.crop_frame = crop_frame
        self.direction_cue = bool(direction_cue)
        self.cue_head = bool(cue_head)
        self.rotation_dropout = float(rotation_dropout)

    def get_config(self):
        return {
            "map_shape": list(self.map_shape), "backbone_depth": self.backbone_depth,
            "num_sa_blocks": self.num_sa_blocks, "crop_size": self.crop_size,
            "xyz_channels": list(self.xyz_channels), "sa_grid": self.sa_grid,
            "sa_channels": self.sa_channels, "attention_heads": self.attention_heads,
            "attention_dropout": self.attention_dropout, "ffn_filters": self.ffn_filters,
            "map_filters": list(self.map_filters), "map_groups": self.map_groups,
            "fc_units": self.fc_units, "rotation_bins": self.rotation_bins,
            "mask_size": self.mask_size, "crop_impl": self.crop_impl, "fusion": self.fusion,
            "rotation_frame": self.rotation_frame, "position_input": self.position_input,
            "map_roi": self.map_roi, "crop_frame": self.crop_frame, "direction_cue": self.direction_cue,
            "cue_head": self.cue_head, "rotation_dropout": self.rotation_dropout,
            "name": self.name, "trainable": self.trainable,
        }

    @classmethod
    def from_config(cls, config):
        return cls(**config)
