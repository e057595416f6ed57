# The two commands of the README:  `make run`  (set up, then the default closed-loop scenario)
#                                  `make test` (set up, then the test suite)
# Set-up is a local virtual environment in .venv. torch is installed first as the CPU build
# (torch==2.13.0) so that the project's `torch>=2.4` requirement never pulls a CUDA build.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
TORCH ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: setup run test bench clean-venv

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

clean-venv:
	rm -rf $(VENV)
