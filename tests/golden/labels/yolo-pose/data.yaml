# Golden Ultralytics YOLO pose dataset (hand-written); frame_0002 is a background image.
train: images/train
val: images/train
names: [part_a, part_b]
kpt_shape: [3, 3]
flip_idx: [0, 2, 1]
