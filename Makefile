# The two commands of the README:  `make run`  (set up, then the default closed-loop scenario)
#                                  `make test` (set up, then the test suite)
# Set-up is a local virtual environment in .venv. torch is installed first as the CPU build
# (torch==2.13.0) so that the project's `torch>=2.4` requirement never pulls a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup run test bench baselines ablation test-sets clean-venv

DATA ?= data/paper
VARIANTS ?= baseline v1 v2 v3 v4 v5 v6 v7

setup: $(STAMP)

$(STAMP): pyproject.toml setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/needle run $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(ARGS)

bench: $(STAMP)
	$(BIN)/needle bench $(ARGS)

# The v3 (ConvX-Corr) and v4 (no motion) baselines with the shipped model's budget (about 1 h each on
# 2 CPU cores), copied next to the shipped model where `needle eval` picks them up.
baselines: $(STAMP)
	$(BIN)/needle train --data $(DATA) --out runs/train-v3 --config lite --variant v3 --seed 0
	$(BIN)/needle train --data $(DATA) --out runs/train-v4 --config lite --variant v4 --seed 0
	cp runs/train-v3/model.pt perception/checkpoints/lite_v3.pt
	cp runs/train-v4/model.pt perception/checkpoints/lite_v4.pt

# Table III: every variant with the one shared budget of perception/training/ablation.toml, then
# `needle eval --ablation` on the first 10 s of each test video.
ablation: $(STAMP)
	mkdir -p runs/ablation-checkpoints
	for v in $(VARIANTS); do \
	  $(BIN)/needle train --data $(DATA) --out runs/ablation/$$v --config perception/training/ablation.toml \
	    --variant $$v --seed 0 --quiet && cp runs/ablation/$$v/model.pt runs/ablation-checkpoints/$$v.pt || exit 1; \
	done
	$(BIN)/needle synth --preset paper --split test --frame-step 1 --max-frames 300 --out data/paper_test_300
	$(BIN)/needle eval --data data/paper_test_300 --ablation runs/ablation-checkpoints --out results/ablation

# The test sets that separate trackers: the hard test set from the fast renderer (~5 min) and from the
# physically based renderer (evaluation only; ~3 CPU-hours for all 18 insertions, so PHYSICS_SEQUENCES
# picks a subset: the default is the six 50-degree insertions, ~4,000 frames). One numba thread per
# export worker, or the workers' thread pools oversubscribe the cores.
PHYSICS_SEQUENCES ?= *_50deg_*
test-sets: $(STAMP)
	$(BIN)/needle synth --preset hard-test --out data/hard_test_fast
	NUMBA_NUM_THREADS=1 $(BIN)/needle synth --preset hard-test --renderer physics --workers 2 \
	  --sequences '$(PHYSICS_SEQUENCES)' --out data/hard_test_physics

clean-venv:
	rm -rf $(VENV)
