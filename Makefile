# The two commands of the README:  `make run`  (set up, then the default closed-loop scenario)
#                                  `make test` (set up, then the test suite)
# Set-up is a local virtual environment in .venv. torch is installed first as the CPU build
# (torch==2.13.0) so that the project's `torch>=2.6` requirement never pulls a CUDA build; every other
# dependency at the tested version of constraints.txt.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup run test bench training-data baselines ablation test-sets clean-venv


setup: $(STAMP)

$(STAMP): pyproject.toml setup.py constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -c constraints.txt -e ".[test]"
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/needle run $(ARGS)

test: $(STAMP)
	$(BIN)/python -m pytest -q $(ARGS)

bench: $(STAMP)
	$(BIN)/needle bench $(ARGS)

# Training data: the randomised fast renderer only (minutes on 2 cores; ~36k images), and its test
# split at full frame rate for the in-domain figures.
training-data: $(STAMP)
	$(BIN)/needle synth --preset randomised --out data/randomised --workers 2
	$(BIN)/needle synth --preset randomised --split test --frame-step 1 --max-frames 300 --out data/randomised_test_300

# The cross-domain comparison (perception/training/campaigns/comparison.toml): the shipped recipe with
# 2 seeds (randomised-zoom.toml), v3 (ConvX-Corr) with 2 seeds, v4 (no motion), the per-submap scan and
# the two recipes it was chosen against (robust, plain lite),
# one budget, two at a time (hours each on a 2-core CPU); stop it any time and run it again to go
# on. Then every finished run on the three test sets (make test-sets, make training-data) with NCC.
CAMPAIGN := $(BIN)/python -m needle.perception.training.campaign
SHIPPED_RUN ?= zoom-s0
baselines: $(STAMP)
	$(CAMPAIGN) perception/training/campaigns/comparison.toml
	$(CAMPAIGN) perception/training/campaigns/comparison.toml --eval
	cp runs/comparison/$(SHIPPED_RUN)/model.pt perception/checkpoints/lite.pt
	cp runs/comparison/v3-s0/model.pt perception/checkpoints/lite_v3.pt
	cp runs/comparison/v4-s0/model.pt perception/checkpoints/lite_v4.pt

# Table III: every variant with the one shared budget (perception/training/campaigns/ablation.toml),
# then needle eval --ablation on the physics-rendered and the in-domain test sets.
ablation: $(STAMP)
	$(CAMPAIGN) perception/training/campaigns/ablation.toml
	$(CAMPAIGN) perception/training/campaigns/ablation.toml --eval

# The test sets that separate trackers: the hard test set from the fast renderer (minutes) and from the
# physically based renderer (evaluation only; CPU-hours for all 18 insertions, so PHYSICS_SEQUENCES
# picks a subset: the default is the six 50-degree insertions, ~4,000 frames). One numba thread per
# export worker, or the workers' thread pools oversubscribe the cores.
PHYSICS_SEQUENCES ?= *_50deg_*
test-sets: $(STAMP)
	$(BIN)/needle synth --preset hard-test --out data/hard_test_fast
	NUMBA_NUM_THREADS=1 $(BIN)/needle synth --preset hard-test --renderer physics --workers 2 \
	  --sequences '$(PHYSICS_SEQUENCES)' --out data/hard_test_physics

clean-venv:
	rm -rf $(VENV)
