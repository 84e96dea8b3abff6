# fleetd: every target bootstraps its own .venv with the pinned dependencies.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# One BLAS thread everywhere: a real-time loop on 2 cores is slower with more (see README).
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1
export MKL_NUM_THREADS := 1
# Python writes the bytecode of what it imports (pytest: of the test modules it rewrites), even
# where the machine sets PYTHONDONTWRITEBYTECODE (as here): see the README.
unexport PYTHONDONTWRITEBYTECODE

.PHONY: venv warm collect test test-slow lint demo bench clean

venv: $(STAMP)

# uv (pinned) installs the pinned set in about 10 s on a cold cache here, where pip took 90 s of
# the suite's 480 s budget (issue 24.4); pip does it when uv cannot be had. No bytecode is
# compiled at install: each module's is written when a process first imports it (above), so
# only what is used is compiled (uv's --compile-bytecode took 25 s for 6,161 files here).
UV_VERSION := 0.13.8

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	( $(BIN)/python -m pip install -q --disable-pip-version-check uv==$(UV_VERSION) && \
	  $(BIN)/uv pip install --python $(BIN)/python \
	    --constraint constraints.txt -e '.[dev]' ) || \
	$(BIN)/python -m pip install --disable-pip-version-check --no-compile \
	  --constraint constraints.txt -e '.[dev]'
	touch $(STAMP)

# The compiled S2 tick and the map's kernels (issue 21), loaded (compiled after a change) once,
# before the processes that use them.
warm: $(STAMP)
	$(BIN)/python -c "import fleetd.control.compiled, fleetd.gridmap_kernels, fleetd.geometry_kernels, fleetd.control.gridplan"

# pytest's rewritten test modules, written once before the workers load them.
collect: $(STAMP)
	$(BIN)/pytest -q --collect-only -m "not slow and not hardware" >$(VENV)/collect.log || \
	  { cat $(VENV)/collect.log; exit 1; }

lint: $(STAMP)
	$(BIN)/ruff check fleetd drivers tools tests
	$(BIN)/mypy

# ruff and mypy (30 s on a fresh clone) beside numba's kernels and pytest's collection (about
# 45 s for the three on two cores); then everything but the `serial` tests on $(TEST_WORKERS)
# pytest-xdist workers (the machine's two cores busy: a fleet test waits on its real-time fleet,
# while another worker computes); then the `serial` tests alone (timing-sensitive under load: an
# e-stop's latency under a flood, a late-tick share).
TEST_WORKERS ?= 3
test: $(STAMP)
	$(MAKE) --no-print-directory -j3 lint warm collect
	$(BIN)/pytest -q -m "not slow and not hardware and not serial" -n $(TEST_WORKERS) \
	  --dist worksteal --durations=30
	$(BIN)/pytest -q -m "serial and not slow and not hardware"

# Everything but the hardware checks, slow ones included, with hypothesis drawing new examples.
test-slow: lint warm
	HYPOTHESIS_PROFILE=explore $(BIN)/pytest -q -m "not hardware"

demo: warm
	$(BIN)/fleetd demo --config config/square4.yaml

bench: warm
	$(BIN)/python -m tools.bench

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
