# annotate-convert parameters of the demo pipeline (keys: `binpick annotate-convert x -o y --print-params`).
# The rendered dataset split into splits/train and splits/val (the same as `--split 8:2`).
operation: split
split_ratios: [8, 2]
split_names: [train, val]
