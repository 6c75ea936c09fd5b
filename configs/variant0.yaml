# Variant 0: VS3D LiDAR student (baseline row) (DESIGN.md section 8, section 10).
_base_: base.yaml
name: variant0
student:
  variant: 0
  proposals: upm
  backbone: vs3d
  num_sa_blocks: 0
