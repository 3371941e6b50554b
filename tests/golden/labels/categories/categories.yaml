# Golden binpick.categories file (hand-written): two classes with keypoints.
schema: binpick.categories
schema_version: 1
categories:
  - name: part_a
    id: 1
    supercategory: part
    keypoints: [tip, left, right]
    skeleton: [[1, 2], [1, 3]]
    flip_pairs: [[2, 3]]
    kpt_oks_sigmas: [0.025, 0.035, 0.035]
  - name: part_b                  # id (2) and supercategory (part_b) left to their defaults
    keypoints: [end_1, end_2, middle]
    skeleton: [[1, 3], [3, 2]]
    flip_pairs: [[1, 2]]
    kpt_oks_sigmas: [0.05, 0.05, 0.04]
