# estimate-pose parameters of the demo pipeline (keys: `binpick estimate-pose x -o y --print-params`).
method: planar-keypoints  # paper 000 §2.4: the flat usb_pack's plane and its four corners
min_score: 0.5            # detections below this (infer keeps all from 0.001) are not solved
