# simulate-pick parameters of the cuboids pipeline (keys: `binpick simulate-pick -o x --print-params`).
# Perception: the oracle with TRAIN=0 (no shipped model), the trained network with TRAIN=1.
episodes: 4
objects: [soap, tissue, calcium_tablet]
parts_per_bin: [6, 8]
grasp_gripper: robotiq_2f140
pose_method: pnp
