# render-dataset parameters of the cuboids pipeline (keys: `binpick render-dataset -o x --print-params`).
# 60 frames of mixed soaps, tissue boxes and calcium tablets (DOPE cuboid keypoints): 48 to train on,
# 12 held out. At most 12 of these larger parts fit the bin filled to 30 %.
objects: [soap, tissue, calcium_tablet]
num_images: 60
min_objects: 6
max_objects: 12
dr_fraction: 0.5
preview_images: 4
compress_frames: true
