# train parameters of the demo pipeline, used with TRAIN=1 (keys: `binpick train x -o y --print-params`).
# 48 rendered frames make a weak model; the shipped one (TRAIN=0) saw 1500.
input_size: 320
epochs: 100
batch_size: 16
patience: 20
max_time_s: 1800         # a bound for a slow machine: half an hour
