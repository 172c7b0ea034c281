# ShapeNet6D factory — user-facing entry points. Every target sets the project up on first use.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed-$(shell cat pyproject.toml | cksum | cut -d' ' -f1)
SHARDS  ?= 2
OUT     ?= data/shapenet6d
CONFIG  ?= default
WORKERS ?= 1

.PHONY: setup test test-fast lint render demo bench bench-render bench-data bench-io bench-pose bench-train bench-eval bench-export setup-bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[render,train,dev,cluster,bench,remote]'
	@# open3d (the pose baseline's peer) needs Debian's libusb-1.0-0; install it when we can (root + apt).
	@dpkg -s libusb-1.0-0 >/dev/null 2>&1 || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
	  (apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null) || \
	  echo "note: libusb-1.0-0 missing: open3d baselines will be skipped"; }
	@rm -f $(VENV)/.installed-*
	@touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# Everything that needs neither Blender nor torch: seconds.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not bpy and not torch"

lint: $(STAMP)
	$(BIN)/ruff check .

render: $(STAMP)
	$(BIN)/python -m generator render --out $(OUT) --shards $(SHARDS) --config $(CONFIG) --workers $(WORKERS)

# The CPU training demo (docs/results.md): render the `small` preset's 60 objects drawn with seed 1 (--seed 1: a
# draw of the embedded library on which no setting of the project was ever tuned), train the `small` trainer preset
# on the training objects (validating and choosing best.pt on the validation objects), tune every eval-side option
# and each baseline's settings on the validation objects (--objects val --sweep), then evaluate the test objects
# once with what validation chose (--tuned) and print the table. The split (split.json): every third object is a
# test object (20), a seeded quarter of the others validates (10), 30 train. Fit and eval run torch on one thread
# (the numbers do not depend on the machine's core count). DEMO=dir picks the dataset folder.
DEMO    ?= data/small
demo: $(STAMP)
	$(BIN)/python -m generator render --out $(DEMO) --shards 40 --config small --workers $(WORKERS) --seed 1
	OMP_NUM_THREADS=1 $(BIN)/python -m trainer fit --data $(DEMO) --out runs/small --config small
	OMP_NUM_THREADS=1 $(BIN)/python -m trainer eval --data $(DEMO) --checkpoint runs/small/best.pt --objects val \
	  --sweep --max-queries 20 --out evals/small-val
	OMP_NUM_THREADS=1 $(BIN)/python -m trainer eval --data $(DEMO) --checkpoint runs/small/best.pt \
	  --tuned evals/small-val --max-queries 20 --out evals/small

# Benchmarks print ratios measured side by side in one run (never timed assertions in tests).
bench: bench-render bench-data bench-io bench-pose bench-train bench-eval

# The pipeline without and with prefetching, side by side. DEVICE=gpu renders on the first GPU backend Cycles finds
# (OptiX, CUDA, HIP, Metal, oneAPI), else the CPU; SAMPLES=1 is a short run on a CPU (minutes); PATH_TRACE: the
# path-tracing seconds per frame of the GPU the throughput is projected for.
DEVICE  ?= CPU
SAMPLES ?= 16
PATH_TRACE ?= 1.0
bench-render: $(STAMP)
	$(BIN)/python -m bench.render --width 640 --height 480 --samples $(SAMPLES) --objects 5 --views 4 --scenes 2 \
	  --device $(DEVICE) --assume-path-trace $(PATH_TRACE)

bench-data: $(STAMP)
	$(BIN)/python -m bench.data

# Bytes and decode ms per frame: shard format v1, v2 and the BOP export of the same frames. DATA=dir reuses a
# dataset; without it a small default-preset one is rendered into (or reused from) data/bench-io.
bench-io: $(STAMP)
	$(BIN)/python -m bench.io $(if $(DATA),--data $(DATA))

# Open3D is the peer for the pose solver: a benchmark-only extra (needs Debian's libusb-1.0-0).
setup-bench: $(STAMP)
	@$(BIN)/python -c "import open3d" >/dev/null 2>&1 || { echo "open3d does not import (see make setup)"; exit 1; }

bench-pose: setup-bench
	$(BIN)/python -m bench.pose

bench-train: $(STAMP)
	$(BIN)/python -m bench.train

# Eval per query at 16 support views: network and pose time with and without the per-object support cache.
bench-eval: $(STAMP)
	$(BIN)/python -m bench.eval

# Start-up cost of many shards (issue 38, docs/scaling.md "Many shards"): N hard-linked copies of one small shard,
# for each N the time and peak RSS of fit --steps 0 (start-up and whole), stats, verify --workers 2 and
# open_dataset + the episode index, and the ratio of the largest N to the smallest. SCALE_SHARDS=300,3000,30000
# adds the 30,000-shard dataset (minutes: 180k hard links, verify decodes 120k frames).
SCALE_SHARDS ?= 300,3000
.PHONY: bench-scale
bench-scale: $(STAMP)
	$(BIN)/python -m bench.scale --shards $(SCALE_SHARDS)

# Many objects (docs/scaling.md "Many objects"): dataset.json version 2 (one file) vs 3 (objects.json apart) at
# OBJECTS objects: bytes, open_dataset, and the bytes a second open of a dataset URL fetches.
OBJECTS ?= 12000
.PHONY: bench-objects
bench-objects: $(STAMP)
	$(BIN)/python -m bench.objects --objects $(OBJECTS)

clean:
	rm -rf $(VENV) .pytest_cache

# Frames per second of export-bop: the previous exporter (z-buffer amodal masks) vs the new one in one process
# and with --workers 2, side by side in one run, outputs compared. DATA=dir reuses a dataset; without it a 640x480
# default-preset-like one is rendered with the fake renderer into (or reused from) data/bench-export.
bench-export: $(STAMP)
	$(BIN)/python -m bench.export $(if $(DATA),--data $(DATA))
