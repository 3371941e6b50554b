# infer parameters of the demo pipeline (keys: `binpick infer MODEL x -o y --print-params`).
# evaluate needs nearly every candidate; estimate-pose and rank-grasps keep their own score floors.
conf_threshold: 0.001
