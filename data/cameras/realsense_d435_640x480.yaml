schema: binpick.camera
schema_version: 1
name: realsense_d435_640x480
description: Intel RealSense D435 colour stream at 640x480 (intrinsics of the D435 in paper 001's config), depth aligned to colour.
image_width_px: 640
image_height_px: 480
K:
- [611.028564453125, 0.0, 321.5130615234375]
- [0.0, 611.33837890625, 240.90025329589844]
- [0.0, 0.0, 1.0]
dist: [0.0, 0.0, 0.0, 0.0, 0.0]
depth_min_m: 0.105
depth_max_m: 3.0
