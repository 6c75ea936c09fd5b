# Variant 4: UPM + ResNet50 + 4 SA blocks (DESIGN.md section 8).
_base_: base.yaml
name: variant4
student:
  variant: 4
  proposals: upm
  backbone: resnet50
  num_sa_blocks: 4
