# binpick: set-up, tests, demo, benchmarks. Pipeline recipes live in pipelines/*.mk.
SHELL := /bin/bash
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The CPU build of torch that lies on this machine's disk; an unpinned torch pulls a CUDA build.
TORCH_PIN ?= torch==2.13.0
PYTEST_ARGS ?=

.PHONY: setup test demo demo-cuboids bench bench-render bench-network bench-pose bench-handeye bench-grasps bench-sim clean help

help:
	@echo "make setup    create .venv and install binpick with everything it needs"
	@echo "make test     run the test suite"
	@echo "make demo     the whole chain on usb_packs, rendered data to report (demo_out/demo/report.html);"
	@echo "              TRAIN=1 trains the model (default: 1 with a GPU, else the shipped model), DEVICE=cpu|cuda,"
	@echo "              DEMO_OUT=DIR; make demo-cuboids: soap, tissue, calcium tablets (pnp, Robotiq 2F-140)"
	@echo "              make demo-clean: remove DEMO_OUT; pipelines/demo.mk and README's Pipelines section"
	@echo "make shards   render in shards (make -j), merge, split, train with torchrun (pipelines/shards.mk)"
	@echo "make bench    run every benchmark (make bench-render / bench-network / bench-pose / bench-handeye / bench-grasps / bench-sim: one stage)"

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	@# open3d needs libusb-1.0 at import time; install the Debian package only if it is missing.
	@# python3-venv provides ensurepip on Debian; chromium and its driver run the report's browser test.
	@# Each is installed only when missing.
	@missing=""; \
	$(PY) -c "import ctypes.util, sys; sys.exit(0 if ctypes.util.find_library('usb-1.0') else 1)" || missing="libusb-1.0-0"; \
	$(PY) -c "import ensurepip" 2>/dev/null || missing="$$missing python3-venv"; \
	command -v chromium >/dev/null || missing="$$missing chromium"; \
	command -v chromedriver >/dev/null || missing="$$missing chromium-driver"; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q "$(TORCH_PIN)"
	$(BIN)/python -m pip install -q -e ".[test,onnx]"
	@# numba's on-disk cache: the first rank-grasps would otherwise compile its kernels (about a minute);
	@# a failed warm-up costs only that minute later, so it does not fail the setup
	$(BIN)/python -m binpick_cli.grasp.warmup || echo "warning: the kernel warm-up failed; rank-grasps compiles them on first use"
	touch $@

test: setup
	$(BIN)/python -m pytest -q $(PYTEST_ARGS)

# The stage targets and their variables (DEMO, DEMO_PARAMS, DEMO_OUT, TRAIN, DEVICE) are in
# pipelines/demo.mk, the sharded rendering and torchrun training in pipelines/shards.mk.
SETUP_STAMP := $(VENV)/.installed
demo shards: setup
include pipelines/demo.mk
include pipelines/shards.mk

demo-cuboids:
	$(MAKE) demo DEMO=cuboids

bench: bench-render bench-network bench-pose bench-handeye bench-grasps bench-sim

bench-render: setup
	$(BIN)/python benchmarks/bench_render.py

# latency (multi-task vs single-task variants), training throughput; add an accuracy entry with
# BENCH_NETWORK_ARGS="--accuracy-run RUN_DIR --accuracy-val VAL_DATASET --accuracy-name NAME"
bench-network: setup
	$(BIN)/python benchmarks/bench_network.py $(BENCH_NETWORK_ARGS)

bench-pose: setup
	$(BIN)/python benchmarks/bench_pose.py $(BENCH_POSE_ARGS)

# hand-eye: OpenCV's seven solvers vs the refinement on synthetic pairs, and end to end from rendered images
bench-handeye: setup
	$(BIN)/python benchmarks/bench_handeye.py $(BENCH_HANDEYE_ARGS)

# rank-grasps: top grasps judged by pybullet on rendered bins, family times against one network forward at 320
bench-grasps: setup
	$(BIN)/python benchmarks/bench_grasps.py $(BENCH_GRASPS_ARGS)

# simulate-pick: seeded bins emptied by the Panda (oracle and network perception), simulation speed
bench-sim: setup
	$(BIN)/python benchmarks/bench_sim.py $(BENCH_SIM_ARGS)

clean:
	rm -rf demo_out $(DEMO_OUT) $(SHARDS_OUT) benchmarks/work .pytest_cache
	@# numba's compiled kernels: its cache misses edits to a kernel another file's kernel calls
	find binpick_cli -name '*.nbi' -delete -o -name '*.nbc' -delete
