# Variant 1: UPM + ResNet53 + 2 SA blocks (DESIGN.md section 8).
_base_: base.yaml
name: variant1
student:
  variant: 1
  proposals: upm
  backbone: resnet53
  num_sa_blocks: 2
