schema: binpick.camera
schema_version: 1
name: kinect_v1_640x480
description: Microsoft Kinect v1 RGB at 640x480 with the intrinsics of the BOP LM/LM-O test scenes.
image_width_px: 640
image_height_px: 480
K:
- [572.4114, 0.0, 325.2611]
- [0.0, 573.57043, 242.04899]
- [0.0, 0.0, 1.0]
dist: [0.0, 0.0, 0.0, 0.0, 0.0]
depth_min_m: 0.4
depth_max_m: 4.0
