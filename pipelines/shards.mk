# Distributed recipe, included by the top-level Makefile: render-dataset in SHARDS shards (each a
# separate target, so `make -j` renders them in parallel here and a cluster can run one per
# machine), reunited with render-dataset --merge (the same dataset as one run), optionally merged
# with other datasets by annotate-convert --merge, split, and trained with torchrun (PyTorch DDP:
# one process per GPU, gloo processes on a CPU).
#
#   make -j4 shards SHARDS=4                       # then $(SHARDS_OUT)/train/best.pt
#   make shards SHARDS_EXTRA=labels/real_ds        # real labels (annotate-convert --from coco ...) added
#   make shards TORCHRUN_ARGS='--nnodes 2 --node-rank 0 --rdzv-backend c10d --rdzv-endpoint host:29400 --nproc-per-node 8'
SHARDS ?= 4
SHARDS_PARAMS ?= pipelines/demo
SHARDS_OUT ?= demo_out/shards
SHARDS_EXTRA ?=
# GPUS and DEVICE come from pipelines/demo.mk: one process per GPU, else two on the CPU.
NPROC ?= $(if $(filter-out 0,$(GPUS)),$(GPUS),2)
TORCHRUN_ARGS ?= --standalone --nproc-per-node $(NPROC)

SP := $(SHARDS_PARAMS)
SO := $(SHARDS_OUT)
# N in the folder name: shard 1 of 4 is other scenes than shard 1 of 2.
SHARD_DIRS := $(foreach i,$(shell seq 1 $(SHARDS)),$(SO)/part-$(i)-of-$(SHARDS))
SHARDS_SET := $(if $(SHARDS_EXTRA),$(SO)/merged,$(SO)/dataset)

# The extra datasets, remade like demo.mk's .model when they change: Make would not see a
# different list (or none) whose files are older than the split.
ifneq ($(shell cat '$(SO)/.extra' 2>/dev/null || echo '$(SHARDS_EXTRA)'),$(strip $(SHARDS_EXTRA)))
$(SO)/.extra: FORCE
endif

.PHONY: shards

# No recipe, so that `make -q shards` can say up to date.
shards: $(SO)/train/best.pt

$(SO)/.extra:
	@mkdir -p $(@D)
	echo '$(strip $(SHARDS_EXTRA))' > $@

$(SO)/part-%-of-$(SHARDS)/coco.json: $(SP)/render-dataset.yaml | $(SETUP_STAMP)
	$(BINPICK) render-dataset -o $(@D) --params $< --seed 0 --shard $*/$(SHARDS)

$(SO)/dataset/coco.json: $(SHARD_DIRS:%=%/coco.json)
	$(BINPICK) render-dataset --merge $(SHARD_DIRS) -o $(@D)

# ids renumbered, classes unified by name
$(SO)/merged/coco.json: $(SO)/dataset/coco.json $(SHARDS_EXTRA:%=%/coco.json) $(SO)/.extra
	$(BINPICK) annotate-convert $(SO)/dataset $(SHARDS_EXTRA) -o $(@D) --merge

$(SO)/splits/meta.json: $(SHARDS_SET)/coco.json $(SO)/.extra $(SP)/annotate-convert.yaml
	$(BINPICK) annotate-convert $(SHARDS_SET) -o $(@D) --params $(SP)/annotate-convert.yaml --seed 0

# --batch-size (train.yaml's batch_size) is the total over all processes; the first one writes train/.
$(SO)/train/best.pt: $(SO)/splits/meta.json $(SP)/train.yaml
	$(BIN)/torchrun $(TORCHRUN_ARGS) -m binpick_cli train $(SO)/splits -o $(@D) --params $(SP)/train.yaml \
	    --device $(DEVICE) --seed 0
	@echo "model: $(abspath $@)"
