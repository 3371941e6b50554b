schema: binpick.object
schema_version: 1
name: tissue
unit: m
description: Tissue box of paper 001, 135 x 100 x 70 mm (DOPE cuboid keypoints).
mesh: mesh.obj
color_rgb: [0.95, 0.95, 0.98]
mass_kg: 0.08
friction: 0.5
classes:
- name: tissue
  keypoints:
    names: [front_top_right, front_top_left, front_bottom_left, front_bottom_right,
      rear_top_right, rear_top_left, rear_bottom_left, rear_bottom_right, center]
    points:
    - [0.0675, 0.05, 0.035]
    - [-0.0675, 0.05, 0.035]
    - [-0.0675, -0.05, 0.035]
    - [0.0675, -0.05, 0.035]
    - [0.0675, 0.05, -0.035]
    - [-0.0675, 0.05, -0.035]
    - [-0.0675, -0.05, -0.035]
    - [0.0675, -0.05, -0.035]
    - [0, 0, 0]
    oks_sigmas: [0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05, 0.05]
  skeleton:
  - [1, 2]
  - [2, 3]
  - [3, 4]
  - [4, 1]
  - [5, 6]
  - [6, 7]
  - [7, 8]
  - [8, 5]
  - [1, 5]
  - [2, 6]
  - [3, 7]
  - [4, 8]
symmetry:
  discrete:
  - - [1.0, 0.0, 0.0, 0.0]
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  - - [-1.0, 0.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  - - [-1.0, 0.0, 0.0, 0.0]
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
