"""Pose estimation methods of estimate-pose (numpy, OpenCV, Open3D; no file IO, no CLI).

Every method takes a `View` (one frame's camera and depth) and an `Observation` (one instance:
mask, keypoints, class) plus the object model, and returns a `PoseEstimate`: a pose in the camera
frame, or `ok=False` with a failure reason, never a made-up pose.
"""
