# train parameters of the cuboids pipeline, used with TRAIN=1 (keys: `binpick train x -o y --print-params`).
input_size: 320
epochs: 100
batch_size: 16
patience: 20
time_budget_s: 1800      # half an hour at most: on a slow machine fewer epochs, the lr decay fitted to them
