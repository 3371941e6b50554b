# estimate-pose parameters of the cuboids pipeline (keys: `binpick estimate-pose x -o y --print-params`).
method: pnp               # paper 001: the 8 cuboid corners + centre against the 2D keypoints
min_score: 0.5
