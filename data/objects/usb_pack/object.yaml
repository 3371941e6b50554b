schema: binpick.object
schema_version: 1
name: usb_pack
unit: m
description: 'Thin planar pack as in paper 000 (USB packs): 100 x 60 x 10 mm, two
  visible sides.'
mesh: mesh.obj
texture: texture.png
color_rgb: [0.9, 0.9, 0.9]
mass_kg: 0.035
friction: 0.5
classes:
- name: usb_pack_front
  view_normal_obj: [0, 0, 1]
  keypoints:
    names: [corner_1, corner_2, corner_3, corner_4]
    points:
    - [-0.05, -0.03, 0.005]
    - [0.05, -0.03, 0.005]
    - [0.05, 0.03, 0.005]
    - [-0.05, 0.03, 0.005]
    oks_sigmas: [0.05, 0.05, 0.05, 0.05]
  skeleton:
  - [1, 2]
  - [2, 3]
  - [3, 4]
  - [4, 1]
- name: usb_pack_back
  view_normal_obj: [0, 0, -1]
  keypoints:
    names: [corner_1, corner_2, corner_3, corner_4]
    points:
    - [0.05, -0.03, -0.005]
    - [-0.05, -0.03, -0.005]
    - [-0.05, 0.03, -0.005]
    - [0.05, 0.03, -0.005]
    oks_sigmas: [0.05, 0.05, 0.05, 0.05]
  skeleton:
  - [1, 2]
  - [2, 3]
  - [3, 4]
  - [4, 1]
symmetry:
  discrete:
  - - [-1.0, 0.0, 0.0, 0.0]
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, 1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  - - [1.0, 0.0, 0.0, 0.0]
    - [0.0, -1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
  - - [-1.0, 0.0, 0.0, 0.0]
    - [0.0, 1.0, 0.0, 0.0]
    - [0.0, 0.0, -1.0, 0.0]
    - [0.0, 0.0, 0.0, 1.0]
