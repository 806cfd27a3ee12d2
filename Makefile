# Each target does its own setup: a fresh machine needs only python3.11 and make.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
CODE := common edge trainer experiments demo bench tests

.PHONY: demo test lint imports typecheck pytest faults fuzz locks bench-fleet bench-sim bench-inference bench-student bench-curve bench-ros2 bench-round-recipe bench-gated-online bench-ddp gpu-check experiment-small clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# The CPU build on this disk; on a GPU box the same pin takes the CUDA build.
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/rangeteach demo --out out/demo

test: lint imports typecheck pytest

lint: $(STAMP)
	$(BIN)/ruff check $(CODE)
	$(BIN)/ruff format --check $(CODE)

# The rooms' layers: the import contracts in pyproject.toml.
imports: $(STAMP)
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy $(CODE)

pytest: $(STAMP)
	$(BIN)/pytest -W error

faults: $(STAMP)
	$(BIN)/pytest -W error -m faults

# The decoders' property tests with 100x the inputs CI tries, new ones each run.
fuzz: $(STAMP)
	RANGETEACH_FUZZ_EXAMPLES=20000 $(BIN)/pytest -W error -p no:logging tests/common/wire/test_fuzz.py \
		--hypothesis-show-statistics -q

# Hashed lock files per role (uv pip compile, from PyPI): the edge's for every platform
# without torch (a robot installs torch's CPU build from torch's index first), the
# trainer's for x86_64 Linux with torch's CUDA build at the pin above.
LOCK := $(BIN)/uv pip compile pyproject.toml --python-version 3.11 --generate-hashes \
	--custom-compile-command "make locks"
locks: $(STAMP)
	$(BIN)/python -m pip install -q uv
	$(LOCK) --extra edge --extra onnx --universal --override deploy/locks/without-torch.txt \
		-o deploy/locks/edge.txt
	$(LOCK) --extra trainer --extra onnx --python-platform x86_64-unknown-linux-gnu \
		--constraint deploy/locks/torch.txt -o deploy/locks/trainer.txt

bench-fleet: $(STAMP)
	$(BIN)/python -m bench.fleet_load --robots 1 2 4 8 16 --seconds 20

bench-sim: $(STAMP)
	$(BIN)/python -m bench.sim_speed

bench-ros2: $(STAMP)
	$(BIN)/python -m bench.ros2_latency

bench-inference: $(STAMP)
	$(BIN)/python -m bench.inference_speed --scans 30

bench-student: $(STAMP)
	$(BIN)/python -m bench.student_speed --scans 40

bench-curve: $(STAMP)
	$(BIN)/python -m bench.curve --plot docs/curve.png

bench-round-recipe: $(STAMP)
	$(BIN)/python -m bench.round_recipe

# Online rounds behind the gate: the running version's held-out AP0.5 per round.
bench-gated-online: $(STAMP)
	$(BIN)/python -m bench.gated_online --rounds 5 --plot docs/gated-online.png

# A round's training step as a torchrun job of 2 gloo processes against one process.
bench-ddp: $(STAMP)
	$(BIN)/python -m bench.ddp

# On a box with CUDA: the job with nccl, a GPU per process (2, or 1 on a one-GPU box);
# exits 1 unless it trains as one process does.
gpu-check: $(STAMP)
	$(BIN)/python -m bench.ddp --device cuda --check

experiment-small: $(STAMP)
	$(BIN)/rangeteach experiment paper --scale small

clean:
	rm -rf $(VENV) out .mypy_cache .ruff_cache .pytest_cache .import_linter_cache
