# Golden Ultralytics YOLO segmentation dataset (hand-written); val points at the training images.
path: .
train: images/train
val: images/train
names:
  0: part_a
  1: part_b
