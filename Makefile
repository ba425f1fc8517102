# Everything runs inside .venv, which the targets create and fill on first use.
# The stack needs Python 3.9-3.11 (setup.py); prefer 3.11 where several are installed.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
# TF_BUILD=gpu installs the CUDA build of the same TensorFlow release instead of tensorflow-cpu (setup.py).
# The choice sticks: once .venv holds the gpu build, a plain `make test` keeps it rather than rebuilding
# the cpu stamp; `make TF_BUILD=cpu ...` switches back.
TF_BUILD ?= $(if $(wildcard $(VENV)/.installed-gpu),gpu,cpu)
OTHER_TF := $(if $(filter gpu,$(TF_BUILD)),tensorflow-cpu,tensorflow)
STAMP := $(VENV)/.installed-$(TF_BUILD)
DEMO_DIR ?= demo_out
DEMO_FLAGS ?=

.PHONY: test test-fast lint format demo bench clean

# Both TensorFlow builds install the `tensorflow` module: the one left over from the other build is removed
# first, or it would shadow the new one.
$(STAMP): setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip
	$(BIN)/python -m pip uninstall -y $(OTHER_TF)
	DFPNET_TF_BUILD=$(TF_BUILD) $(BIN)/python -m pip install -e ".[test]"
	rm -f $(VENV)/.installed $(VENV)/.installed-*
	touch $(STAMP)

# The whole suite, slow tests included, two workers (the machine has two cores). With worksteal, a worker
# that runs out of tests takes queued ones from the other instead of idling behind a long test. The
# twenty slowest tests are listed at the end, so that a test that grew slow shows in every run.
test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist worksteal --durations=20 tests

# The formatter's check and the linter (ruff.toml); `make format` rewrites the tree the way lint wants it.
lint: $(STAMP)
	$(BIN)/ruff format --check .
	$(BIN)/ruff check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

# The quick loop during development: everything not marked slow.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist worksteal -m "not slow" tests

# DEMO_FLAGS passes flags to the demo, e.g. DEMO_FLAGS=--train_minutes=0 to train without the time budget.
demo: $(STAMP)
	$(BIN)/python -m dfpnet_tf.demo --out=$(DEMO_DIR) $(DEMO_FLAGS)

# Every benchmark, one after another in one process tree (benchmarks/run_all.py): a progress line per
# stage, one JSON with every figure, its settings and its ratio to the reference convolution. Training is
# measured at a reduced batch so that the whole run fits 15 minutes on 2 cores (docs/RESULTS.md).
bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py --out=bench_out/bench.json

clean:
	rm -rf $(VENV) $(DEMO_DIR) bench_out build *.egg-info
