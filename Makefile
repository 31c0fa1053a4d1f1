# Two commands do all set-up on a fresh machine (see README):
#   make demo   - the main job on the built-in default
#   make test   - lint + the whole test suite (+ its core on the numpy path, numba cache empty)
# Both create .venv (Python 3.10+, ROS 2 Jazzy from the PyPI wheels) on first use.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-ray lint bench bench-extra bench-tfq experiments clean

$(STAMP): requirements.txt setup.py
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -r requirements.txt
	$(BIN)/python -m pip install --quiet --no-deps -e .
	$(BIN)/cq2l warmup
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/cq2l demo

# Style, the layers (import contracts in pyproject.toml) and the core's types.
lint: $(STAMP)
	$(BIN)/ruff check cq2l_ros test benchmarks scripts launch setup.py
	$(BIN)/lint-imports
	$(BIN)/mypy

# The core again as a user on another machine runs it: the numpy path (CQ2L_BACKEND=numpy)
# and the compiled kernels built from an empty numba cache (the tests that force them); about
# a minute on a quiet machine.
PORTABLE_TESTS := test/test_quantum.py test/test_qfunctions.py test/test_learners.py test/test_kernels.py \
	test/test_stacked.py test/test_checkpoint.py test/test_task.py test/test_single_qubit.py test/test_bc.py

test: lint
	$(BIN)/python -m pytest -q
	cache=$$(mktemp -d) && CQ2L_BACKEND=numpy NUMBA_CACHE_DIR=$$cache $(BIN)/python -m pytest -q $(PORTABLE_TESTS); \
		status=$$?; rm -rf $$cache; exit $$status

# Ray is heavy and optional: the default test run skips its test (and says so); this runs it.
test-ray: $(STAMP)
	$(BIN)/python -m pip install --quiet -r requirements-ray.txt
	$(BIN)/python -m pytest -q test/test_sweep_ray.py

bench-extra: $(STAMP)
	$(BIN)/python -m pip install --quiet -r requirements-bench.txt

# TensorFlow Quantum in a venv of its own (its TensorFlow and numpy pins clash with ours);
# `cq2l bench --peers` runs it there, beside our update, when .venv-tfq exists.
TFQ_VENV ?= .venv-tfq
TFQ_STAMP := $(TFQ_VENV)/.installed

$(TFQ_STAMP): requirements-tfq.txt
	$(PYTHON) -m venv $(TFQ_VENV)
	$(TFQ_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(TFQ_VENV)/bin/python -m pip install --quiet -r requirements-tfq.txt
	$(TFQ_VENV)/bin/python -m pip install --quiet --no-deps -e .
	touch $(TFQ_STAMP)

bench-tfq: $(TFQ_STAMP)

# The core benchmark, then every peer verified and timed against ours (TFQ when .venv-tfq exists).
bench: bench-extra
	$(BIN)/cq2l bench
	$(BIN)/cq2l bench --peers

experiments: $(STAMP)
	$(BIN)/python scripts/experiments.py

clean:
	rm -rf $(VENV) $(TFQ_VENV) build install log .pytest_cache .ruff_cache .mypy_cache
