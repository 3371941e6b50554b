# The demo pipelines, included by the top-level Makefile: every stage from rendered data to the
# report, one file target per stage output, so Make reruns exactly what a changed params YAML
# (or model) affects. `make demo` runs pipelines/demo/, `make demo DEMO=cuboids` pipelines/cuboids/.
#
# RUN_DIR layout ($(DEMO_OUT); the report command reads it):
#   dataset/  splits/{train,val}/  train/ (TRAIN=1)  predictions.json  metrics.json  plots/detection/
#   poses.json  pose_metrics.json  plots/poses/  grasps.json  grasps_overlay/  sim/  .model
#   report.html  report.md  report_files/
BIN ?= .venv/bin
BINPICK = $(BIN)/binpick
# The installation's stamp (set by the top Makefile): the first stages wait for it, so that
# `make -j demo` on a fresh checkout sets up first; order-only, so a reinstall reruns nothing.
SETUP_STAMP ?=

DEMO ?= demo
DEMO_PARAMS ?= pipelines/$(DEMO)
DEMO_OUT ?= demo_out/$(DEMO)

# GPUs, counted once per make run (nvidia-smi -L lists none without a usable driver and card).
ifeq ($(origin GPUS),undefined)
GPUS := $(shell nvidia-smi -L 2>/dev/null | grep -c '^GPU')
endif
TRAIN ?= $(if $(filter-out 0,$(GPUS)),1,0)
DEVICE ?= $(if $(filter-out 0,$(GPUS)),cuda,cpu)
ifneq ($(filter-out 0 1,$(TRAIN)),)
$(error TRAIN must be 0 or 1, got '$(TRAIN)')
endif

# A pipeline's settings that are no stage parameter: DEMO_MODEL, the checkpoint used with TRAIN=0
# (unset or empty: perception from the ground truth).
ifeq ($(wildcard $(DEMO_PARAMS)/pipeline.mk),)
$(warning $(DEMO_PARAMS)/pipeline.mk not found: no DEMO_MODEL, so with TRAIN=0 perception comes from the ground truth)
endif
-include $(DEMO_PARAMS)/pipeline.mk

P := $(DEMO_PARAMS)
O := $(DEMO_OUT)
MODEL := $(if $(filter 1,$(TRAIN)),$(O)/train/best.pt,$(DEMO_MODEL))

# $(O)/.model names the model the outputs were made with (a path, or none). Make cannot see a
# change of TRAIN or DEMO_MODEL itself: when the file says another model, it is remade (FORCE),
# which makes everything made with the old model older than it. Only read at parse time, so
# `make -n` and `make -q` change nothing.
# absolute, so that DEMO_OUT=x and DEMO_OUT=./x name the same model
MODEL_LINE := $(or $(abspath $(MODEL)),none)
ifneq ($(shell cat '$(O)/.model' 2>/dev/null || echo '$(MODEL_LINE)'),$(MODEL_LINE))
$(O)/.model: FORCE
endif

.PHONY: demo demo-clean FORCE

# No recipe: a phony target with one would always count as out of date for `make -q demo`.
demo: $(O)/report.html

demo-clean:
	rm -rf $(O)

$(O)/dataset/coco.json $(O)/sim/report.json: | $(SETUP_STAMP)

$(O)/.model:
	@mkdir -p $(@D)
	echo '$(MODEL_LINE)' > $@

FORCE:

$(O)/dataset/coco.json: $(P)/render-dataset.yaml
	$(BINPICK) render-dataset -o $(O)/dataset --params $< --seed 0

# annotate-convert.yaml holds operation: split and the ratios, so editing them reruns the split.
$(O)/splits/meta.json: $(O)/dataset/coco.json $(P)/annotate-convert.yaml
	$(BINPICK) annotate-convert $(O)/dataset -o $(O)/splits --params $(P)/annotate-convert.yaml --seed 0

$(O)/train/best.pt: $(O)/splits/meta.json $(P)/train.yaml
	$(BINPICK) train $(O)/splits -o $(O)/train --params $(P)/train.yaml --device $(DEVICE) --seed 0

ifneq ($(MODEL),)
# Perception by the network (trained here, or the pipeline's shipped checkpoint).
$(O)/predictions.json: $(MODEL) $(O)/.model $(O)/splits/meta.json $(P)/infer.yaml
	$(BINPICK) infer $(MODEL) $(O)/splits/val -o $@ --params $(P)/infer.yaml --device $(DEVICE)

$(O)/metrics.json: $(O)/predictions.json $(P)/evaluate.yaml
	$(BINPICK) evaluate $(O)/splits/val $< -o $@ --plots $(O)/plots/detection --params $(P)/evaluate.yaml

$(O)/poses.json: $(O)/predictions.json $(O)/.model $(P)/estimate-pose.yaml
	$(BINPICK) estimate-pose $(O)/splits/val $< -o $@ --params $(P)/estimate-pose.yaml

$(O)/grasps.json: $(O)/poses.json $(O)/predictions.json $(P)/rank-grasps.yaml
	$(BINPICK) rank-grasps $(O)/splits/val $< --predictions $(O)/predictions.json -o $@ \
	    --overlay $(O)/grasps_overlay --params $(P)/rank-grasps.yaml

$(O)/sim/report.json: $(MODEL) $(O)/.model $(P)/simulate-pick.yaml
	$(BINPICK) simulate-pick -o $(O)/sim --params $(P)/simulate-pick.yaml --model $(MODEL) --device $(DEVICE) --seed 0

DETECTION_OUTPUTS := $(O)/predictions.json $(O)/metrics.json
else
# No model: poses from the ground-truth annotations, the simulation with oracle perception.
$(O)/poses.json: $(O)/splits/meta.json $(O)/.model $(P)/estimate-pose.yaml
	$(BINPICK) estimate-pose $(O)/splits/val --use-gt -o $@ --params $(P)/estimate-pose.yaml

$(O)/grasps.json: $(O)/poses.json $(P)/rank-grasps.yaml
	$(BINPICK) rank-grasps $(O)/splits/val $< -o $@ --overlay $(O)/grasps_overlay --params $(P)/rank-grasps.yaml

$(O)/sim/report.json: $(O)/.model $(P)/simulate-pick.yaml
	$(BINPICK) simulate-pick -o $(O)/sim --params $(P)/simulate-pick.yaml --seed 0

DETECTION_OUTPUTS :=
endif

# Outputs of another model that an earlier run left in RUN_DIR stay out of the report ("" leaves
# an input out): a train/ run when TRAIN=0, the detections when there is no model.
REPORT_SETS := $(if $(filter 1,$(TRAIN)),,--set train_run=) \
               $(if $(MODEL),,--set predictions= --set metrics= --set detection_plots=)

# The same evaluate command as metrics.json; a poses file has other parameters, hence its own YAML.
$(O)/pose_metrics.json: $(O)/poses.json $(P)/evaluate-poses.yaml
	$(BINPICK) evaluate $(O)/splits/val $< -o $@ --plots $(O)/plots/poses --params $(P)/evaluate-poses.yaml

$(O)/report.html: $(DETECTION_OUTPUTS) $(O)/pose_metrics.json $(O)/grasps.json $(O)/sim/report.json \
                  $(if $(filter 1,$(TRAIN)),$(O)/train/best.pt) $(O)/.model $(P)/report.yaml
	$(BINPICK) report $(O) -o $@ --params $(P)/report.yaml $(strip $(REPORT_SETS))
	@echo "report: $(abspath $@)"
