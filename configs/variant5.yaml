# Variant 5: UVPM + ResNet50 + 4 SA blocks (DESIGN.md section 8).
_base_: base.yaml
name: variant5
student:
  variant: 5
  proposals: uvpm
  backbone: resnet50
  num_sa_blocks: 4
