# Settings of the cuboids pipeline that are no stage parameter (read by pipelines/demo.mk).
# No shipped model: with TRAIN=0 poses come from the ground truth and simulate-pick's perception
# is the oracle; TRAIN=1 trains one on the rendered frames.
DEMO_MODEL ?=
