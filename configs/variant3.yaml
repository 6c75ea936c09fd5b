# Variant 3: UPM + ResNet53, no SA block (DESIGN.md section 8).
_base_: base.yaml
name: variant3
student:
  variant: 3
  proposals: upm
  backbone: resnet53
  num_sa_blocks: 0
