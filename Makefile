# One command each: the venv is created on first use (Python >= 3.12 found by tools/find_python.sh)
# and re-synced only when pyproject.toml changes.
VENV   := .venv
PY     := $(VENV)/bin/python
MPIRUN := $(VENV)/bin/mpirun
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test test-serial test-mpi bench lint format clean

$(STAMP): pyproject.toml
	@test -x $(PY) || $$(tools/find_python.sh) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $(STAMP)

# The actuator scene at its default fidelity (README), on DEMO_RANKS ranks: with 2 the
# error estimate's coarse cycle runs on rank 1 beside the fine one on rank 0. One BLAS thread:
# on the shared 2-core machine OpenBLAS threads made the LU 1.3x and a 23k-dof dot product 7x
# slower.
DEMO_RANKS ?= 2
demo: $(STAMP)
	OPENBLAS_NUM_THREADS=1 $(MPIRUN) -n $(DEMO_RANKS) $(PY) -m workbench demo --out $(OUT)/demo

# The serial tests on TEST_WORKERS processes (pytest-xdist; one test file per worker at a time,
# so a file's module fixtures are built once), then the mpi tests under mpirun -n 2.
TEST_WORKERS ?= 2
test: test-serial test-mpi

test-serial: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile tests

test-mpi: $(STAMP)
	$(MPIRUN) -n 2 $(PY) -m pytest -q -m mpi tests -p no:cacheprovider

bench: $(STAMP)
	$(PY) -m pip install -q -e '.[dev,peers]'
	$(PY) -m benchmarks

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format . && $(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(OUT) .pytest_cache
