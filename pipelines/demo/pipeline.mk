# Settings of the demo pipeline that are no stage parameter (read by pipelines/demo.mk).
# With TRAIN=0 infer and simulate-pick use the shipped checkpoint (data/models/README.md).
DEMO_MODEL ?= data/models/usb_pack.pt
