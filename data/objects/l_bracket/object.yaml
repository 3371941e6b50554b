schema: binpick.object
schema_version: 1
name: l_bracket
unit: m
description: 'Sheet-metal L-bracket (80 x 40 x 50 mm, 6 mm thick): a concave industrial
  part for CAD registration.'
mesh: mesh.obj
collision_mesh: collision.obj
color_rgb: [0.62, 0.64, 0.68]
mass_kg: 0.09
friction: 0.4
classes:
- name: l_bracket
  keypoints:
    names: [base_tip_left, base_tip_right, fold_left, fold_right, top_left, top_right]
    points:
    - [0.04, -0.02, -0.025]
    - [0.04, 0.02, -0.025]
    - [-0.04, -0.02, -0.025]
    - [-0.04, 0.02, -0.025]
    - [-0.04, -0.02, 0.025]
    - [-0.04, 0.02, 0.025]
    oks_sigmas: [0.05, 0.05, 0.05, 0.05, 0.05, 0.05]
  skeleton:
  - [1, 2]
  - [1, 3]
  - [2, 4]
  - [3, 4]
  - [3, 5]
  - [4, 6]
  - [5, 6]
symmetry:
  discrete: []
