# Variant 2: UPM + ResNet50 + 2 SA blocks (DESIGN.md section 8).
_base_: base.yaml
name: variant2
student:
  variant: 2
  proposals: upm
  backbone: resnet50
  num_sa_blocks: 2
