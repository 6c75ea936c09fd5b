"""VS3D's LiDAR student, the baseline row "variant 0" (DESIGN.md section 10).

Same inputs / outputs as `StudentNet` (see `wspct3d_tf.models.student`), so
distillation, detection and export treat both alike.

Layout (VS3D's published network):
    map backbone   over the 64 x 512 x 5 map: 3x3 convs 32, 32, pool (1, 2); 32, 32,
                   pool (1, 2); 64, 64, pool (1, 2); 128, 128, pool (2, 2); 128, 128,
                   pool (2, 2); each conv + group norm (4 groups) + ReLU.
                   64 x 512 -> 16 x 16 x 128.
    proposal       crop_and_resize of the map to 32 x 32 minus the bottom centre (x, y, z),
                   convs 32, 32 | 32, 32 | 64, 64 | 128, 128 with 2x2 max-pools between
                   (32 -> 16 -> 8 -> 4), group norm + ReLU. Output [N, 4, 4, 128].
    fusion         flattened proposal features concatenated with the flattened 2 x 2
                   RoIAlign of the map backbone ([N, 2048 + 512]).
    heads          two FC 256 layers then the 16 rotation bins; two FC 256 then the
                   2-way class.
    decoder        U-Net-like: up-sample x2 and concatenate the proposal branch's skip
                   features (8 x 8 x 64, 16 x 16 x 32, 32 x 32 x 32), two 3x3 convs each,
                   then a 1x1 conv to a 32 x 32 two-class mask (resized to mask_size
                   when that differs from the crop).
"""

from __future__ import annotations

import keras

from wspct3d_tf.models.student import student_heads, student_inputs
from wspct3d_tf.models.student_layers import Conv2DBlock, ProposalCrop, RoIAlign, check_rotation_frame

VS3D_MAP_STAGES = ((32, (1, 2)), (32, (1, 2)), (64, (1, 2)), (128, (2, 2)), (128, (2, 2)))  # VS3D backbone
VS3D_CROP_STAGES = (32, 32, 64, 128)  # VS3D per-proposal convs, 2x2 pools between
VS3D_FC_UNITS = (256, 256)            # VS3D: two FC 256 layers per head


@keras.saving.register_keras_serializable(package="wspct3d")
class VS3DStudent(keras.Model):
    """VS3D's student network in Keras 3; see the module docstring.

    Args:
        map_shape: (H, W, C) of the XYZ map (VS3D: 64, 512, 5); H divisible by 4, W by 32.
        crop_size: per-proposal crop side (VS3D: 32); divisible by 8.
        roi_size: RoIAlign side on the map backbone (VS3D: 2).
        xyz_channels: map channels holding velodyne x, y, z; empty = none.
        groups: group norm groups (VS3D: 4).
        fc_units: hidden width of the FC heads (VS3D: 256).
        rotation_bins: n (16).
        mask_size: m (VS3D: 32, the crop size).
        crop_impl: "crop_and_resize" or "gather" (RoIAlign; "gather" converts to TFLite).
        rotation_frame: what the rotation bins measure, "rotation_y" (VS3D) or "local" (the
            teacher's local angle, the default, and what students saved before the frame was
            recorded were); recorded so that detectors read a saved student right.
    """

    def __init__(self, map_shape=(64, 512, 5), crop_size: int = 32, roi_size: int = 2, xyz_channels=(0, 1, 2),
                 groups: int = 4, fc_units: int = 256, rotation_bins: int = 16, mask_size: int = 32,
                 crop_impl: str = "crop_and_resize", rotation_frame: str = "local", name: str = "vs3d_student",
                 **kwargs):
        map_shape = tuple(int(s) for s in map_shape)
        xyz_channels = tuple(int(c) for c in (xyz_channels or ()))
        if crop_size % 8:
            raise ValueError(f"VS3DStudent: crop_size must be divisible by 8, got {crop_size}")
        check_rotation_frame(rotation_frame, "VS3DStudent")
        inputs = student_inputs(map_shape)
        xyz_map, boxes, box_indices = inputs["xyz_map"], inputs["boxes"], inputs["box_indices"]
        gn = dict(norm="group", groups=groups)

        feat = xyz_map
        for stage, (filters, pool) in enumerate(VS3D_MAP_STAGES, start=1):
            for k in (1, 2):
                feat = Conv2DBlock(filters, name=f"map_conv{stage}_{k}", **gn)(feat)
            feat = keras.layers.MaxPooling2D(pool, name=f"map_pool{stage}")(feat)  # -> [B, H/4, W/32, 128]

        x = ProposalCrop(crop_size, xyz_channels, impl=crop_impl, name="proposal_crop")(
            [xyz_map, boxes, box_indices, inputs["bottom_centers"]])  # [N, s, s, C]
        skips = []
        for stage, filters in enumerate(VS3D_CROP_STAGES, start=1):
            if stage > 1:
                skips.append(x)
                x = keras.layers.MaxPooling2D(2, name=f"crop_pool{stage - 1}")(x)
            for k in (1, 2):
                x = Conv2DBlock(filters, name=f"crop_conv{stage}_{k}", **gn)(x)
        proposal_feat = x  # [N, s/8, s/8, 128]

        roi = RoIAlign(roi_size, impl=crop_impl, name="roi_align")([feat, boxes, box_indices])  # [N, r, r, 128]
        fused = keras.layers.Concatenate(name="fusion_concat")([
            keras.layers.Flatten(name="proposal_flatten")(proposal_feat),
            keras.layers.Flatten(name="roi_flatten")(roi),
        ])

        for stage, skip in zip(range(len(skips), 0, -1), reversed(skips)):
            x = keras.layers.UpSampling2D(2, name=f"decoder_up{stage}")(x)
            x = keras.layers.Concatenate(name=f"decoder_concat{stage}")([x, skip])
            filters = int(skip.shape[-1])
            for k in (1, 2):
                x = Conv2DBlock(filters, name=f"decoder_conv{stage}_{k}", **gn)(x)
        if crop_size != mask_size:
            x = keras.layers.Resizing(mask_size, mask_size, interpolation="bilinear", name="mask_resize")(x)
        mask_logits = keras.layers.Conv2D(2, 1, name="mask_logits")(x)  # [N, m, m, 2]

        outputs = student_heads(fused, mask_logits, rotation_bins, [fc_units] * len(VS3D_FC_UNITS))
        super().__init__(inputs=inputs, outputs=outputs, name=name, **kwargs)
        self.map_shape = map_shape
        self.crop_size = int(crop_size)
        self.roi_size = int(roi_size)
        self.xyz_channels = xyz_channels
        self.groups = int(groups)
        self.fc_units = int(fc_units)
        self.rotation_bins = int(rotation_bins)
        self.mask_size = int(mask_size)
        self.crop_impl = crop_impl
        self.rotation_frame = rotation_frame

    def get_config(self):
        return {
            "map_shape": list(self.map_shape), "crop_size": self.crop_size, "roi_size": self.roi_size,
            "xyz_channels": list(self.xyz_channels), "groups": self.groups, "fc_units": self.fc_units,
            "rotation_bins": self.rotation_bins, "mask_size": self.mask_size, "crop_impl": self.crop_impl,
            "rotation_frame": self.rotation_frame,
            "name": self.name,
            "trainable": self.trainable,
        }

    @classmethod
    def from_config(cls, config):
        return cls(**config)
