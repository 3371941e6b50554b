schema: binpick.object
schema_version: 1
name: soap
unit: m
description: Soap box of paper 001, 94 x 58 x 32 mm (DOPE cuboid keypoints).
mesh: mesh.obj
color_rgb: [0.95, 0.85, 0.55]
mass_kg: 0.11
friction: 0.5
classes:
- name: soap
  keypoints:
    names: [front_top_right, front_top_left, front_bottom_left, front_bottom_right,
      rear_top_right, rear_top_left, rear_bottom_left, rear_bottom_right, center]
    points:
    - [0.047, 0.029, 0.016]
    - [-0.047, 0.029, 0.016]
    - [-0.047, -0.029, 0.016]
    - [0.047, -0.029, 0.016]
    - [0.047, 0.029, -0.016]
    - [-0.047, 0.029, -0.016]
    - [-0.047, -0.029, -0.016]
    - [0.047, -0.029, -0.016]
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
