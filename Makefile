# Two entry points for a fresh machine: `make demo` (the arm writes a digit on the emulator)
# and `make test` (lint + the whole test suite). Both build the venv inside the repo first.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint models report clean firmware-tools

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	# torch first and pinned, so nothing can resolve an unpinned (CUDA) torch.
	$(BIN)/pip install "torch==2.13.0"
	$(BIN)/pip install -e ".[train,dev,cluster]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m tools.demo --digit 3 --save out/demo

lint: $(STAMP)
	$(BIN)/ruff check .

# gcc-arm-none-eabi + qemu-system-arm for the firmware tests (apt, when missing and permitted)
firmware-tools:
	.ci/firmware-tools

test: $(STAMP) firmware-tools
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The shipped sweep (trainer/sweeps/shipped.toml: ten digits, one CPU each; a re-run skips finished digits and
# resumes killed ones), then export + runtime/models/training.json (tools/make_models.py). SWEEP=--local (the
# default) runs a process pool of CPUs tasks; SWEEP= runs the same tasks on a local Ray cluster, SWEEP="--address
# HEAD:6379" on a running one (docs/training.md, "Sweeps").
SWEEP ?= --local
models: $(STAMP)
	$(BIN)/cal-train sweep trainer/sweeps/shipped.toml $(SWEEP)
	$(BIN)/python -m tools.make_models --spec trainer/sweeps/shipped.toml

report: $(STAMP)
	$(BIN)/cal-eval --models runtime/models --out report --samples 100 --through hil --hil-samples 30 --threads 2 \
		--before report/fig8_before.npz

clean:
	rm -rf $(VENV) build *.egg-info
