# render-dataset parameters of the demo pipeline (keys: `binpick render-dataset -o x --print-params`).
# 60 frames of 8-20 usb_packs: 48 to train on, 12 held out for infer, estimate-pose and rank-grasps.
objects: [usb_pack]
num_images: 60
min_objects: 8
max_objects: 20
dr_fraction: 0.5         # half domain-randomised, half photoreal
preview_images: 4
compress_frames: true    # 1.3 MB instead of 3.1 MB per frame (dataset/ and splits/ both hold them)
