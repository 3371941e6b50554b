# Golden binpick.object file (schema_version 1) in millimetres; tests/test_formats_object_model.py pins
# the loaded values in metres.
schema: binpick.object
schema_version: 1
name: golden_box
unit: mm
description: 20 x 10 x 4 mm box, off-centre in x, for the object-model format tests.
mesh: box.obj
color_rgb: [0.25, 0.5, 0.75]
mass_kg: 0.005
friction: 0.6
classes:
- name: golden_box_top
  view_normal_obj: [0, 0, 2]
  keypoints:
    names: [top_a, top_b, centre]
    points:
    - [20, 5, 2]
    - [0, 5, 2]
    - [10, 0, 0]
  skeleton:
  - [1, 2]
  - [2, 3]
- name: golden_box_bottom
  view_normal_obj: [0, 0, -1]
  keypoints:
    names: [bottom_a]
    points:
    - [20, -5, -2]
symmetry:
  discrete:
  # 180 deg about the box's own z axis (x = 10 mm): x -> 20 - x, y -> -y
  - - [-1, 0, 0, 20]
    - [0, -1, 0, 0]
    - [0, 0, 1, 0]
    - [0, 0, 0, 1]
