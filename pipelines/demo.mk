# The main job on the built-in default object (for now: render a small dataset with previews).
# Each step is a file target, so Make only reruns what changed.
BIN ?= .venv/bin
OUT ?= demo_out
PARAMS := pipelines/demo/render-dataset.yaml

.PHONY: all
all: $(OUT)/dataset/coco.json
	@echo "dataset: $(OUT)/dataset   previews: $(OUT)/dataset/preview/"

$(OUT)/dataset/coco.json: $(PARAMS)
	$(BIN)/binpick render-dataset -o $(OUT)/dataset --params $(PARAMS) --seed 0
