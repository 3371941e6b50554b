# evaluate parameters of the cuboids pipeline for poses.json: the 6D pose metrics
# (keys: `binpick evaluate DATASET poses.json -o x --print-params`, with an existing poses.json).
auc_max_m: 0.1           # ADD(-S) accuracy-threshold curve up to 10 cm (paper 001)
