# simulate-pick parameters of the demo pipeline (keys: `binpick simulate-pick -o x --print-params`).
# The network is the demo's model (--model from the Makefile: shipped, or trained with TRAIN=1).
episodes: 5
objects: [usb_pack]
parts_per_bin: [6, 10]
grasp_gripper: suction_30mm_long   # the 250 mm extension reaches into the 150 mm deep bin
grasp_families: [instance, surface]
