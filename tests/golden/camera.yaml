# Golden binpick.camera file (schema_version 1); tests/test_formats_camera.py pins its loaded values.
schema: binpick.camera
schema_version: 1
name: golden_cam
description: Hand-written intrinsics for a 320x240 test camera with non-zero distortion.
image_width_px: 320
image_height_px: 240
K:
- [300.5, 0.0, 159.25]
- [0.0, 301.75, 119.5]
- [0.0, 0.0, 1.0]
dist: [0.1, -0.05, 0.001, -0.002, 0.01]
depth_min_m: 0.2
depth_max_m: 2.5
