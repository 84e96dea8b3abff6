# fleetd: every target bootstraps its own .venv with the pinned dependencies.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# One BLAS thread everywhere: a real-time loop on 2 cores is slower with more (see README).
export OPENBLAS_NUM_THREADS := 1
export OMP_NUM_THREADS := 1
export MKL_NUM_THREADS := 1

.PHONY: venv warm test test-slow lint demo bench clean

venv: $(STAMP)

# uv (pinned) installs the pinned set in about 10 s on a cold cache here, where pip took 90 s of
# the suite's 480 s budget (issue 24.4); pip does it when uv cannot be had.
# Both write the bytecode of what they install (uv: --compile-bytecode; pip does by default):
# where PYTHONDONTWRITEBYTECODE is set, as here, nothing else would, and every process of the
# suite compiled numpy, pydantic, zenoh's wrappers and numba from source again (1.6 s to start
# `fleetd` instead of 0.8 s; a process-heavy test module's CPU halves with the bytecode).
UV_VERSION := 0.13.8

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	( $(BIN)/python -m pip install -q --disable-pip-version-check uv==$(UV_VERSION) && \
	  $(BIN)/uv pip install --python $(BIN)/python --compile-bytecode \
	    --constraint constraints.txt -e '.[dev]' ) || \
	$(BIN)/python -m pip install --disable-pip-version-check --constraint constraints.txt -e '.[dev]'
	touch $(STAMP)

# The project's own bytecode (the editable install is not compiled by the installer), renewed
# where a source changed; then the compiled S2 tick and the map's kernels (issue 21), loaded
# (compiled after a change) once, before the processes that use them.
warm: $(STAMP)
	$(BIN)/python -m compileall -q fleetd drivers tools tests
	$(BIN)/python -c "import fleetd.control.compiled, fleetd.gridmap_kernels, fleetd.control.gridplan"

lint: $(STAMP)
	$(BIN)/ruff check fleetd drivers tools tests
	$(BIN)/mypy

# Two phases: everything on $(TEST_WORKERS) pytest-xdist workers, then the `serial` tests alone
# (timing-sensitive under load: an e-stop's latency under a flood, a late-tick share).
# ruff and mypy (33 s on a fresh clone) run beside `warm` (numba's kernels, 20 s): two cores.
TEST_WORKERS ?= 2
test: $(STAMP)
	$(MAKE) --no-print-directory -j2 lint warm
	$(BIN)/pytest -q -m "not slow and not hardware and not serial" -n $(TEST_WORKERS) --dist worksteal --durations=30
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
