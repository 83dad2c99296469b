# surfcli: set-up, the main job on the simulated default, tests and benchmarks.
VENV := .venv
PY := $(VENV)/bin/python
SURFCLI := $(VENV)/bin/surfcli
DEMO_RUN ?= runs/demo

.PHONY: setup kernels demo test test-all examples fuzz bench sample-data table1 table2 study-sweeps study-nbv clean

$(VENV)/.installed: pyproject.toml scripts/setup.sh
	bash scripts/setup.sh
	touch $@

setup: $(VENV)/.installed

# The localize path's kernels compiled ahead of time (scripts/build_kernels.py): rebuilt
# when their sources changed since, a no-op otherwise; a failed build leaves numba's JIT.
kernels: setup
	$(PY) scripts/build_kernels.py || true

# The main job on the simulated default (README quick start).
demo: setup
	bash recipes/demo.sh $(DEMO_RUN)

# The suite runs on every core (pytest-xdist), a test file per worker process, so a file's
# module fixtures are built once; TEST_WORKERS=0 runs it in this one process.
TEST_WORKERS ?= auto
XDIST := -n $(TEST_WORKERS) --dist loadfile

test: kernels
	$(PY) -m pytest $(XDIST) tests

# The CI suite plus what it leaves out for time: the killed-and-resumed scans and every
# --help example (make examples).
test-all: kernels
	SURFCLI_TESTS=all SURFCLI_EXAMPLES=all $(PY) -m pytest $(XDIST) tests

# Every --help example run, the expensive ones (CEM, the scans, NBV, the sweeps study) too;
# CI runs the rest (tests/test_help_examples.py).
examples: setup
	SURFCLI_EXAMPLES=all $(PY) -m pytest tests/test_help_examples.py

# The property-based attack on every reader and on cheap commands' option values, 20 times
# the CI run's cases (about 28,000), random rather than the CI run's fixed draws.
fuzz: setup
	SURFCLI_FUZZ=long $(PY) -m pytest tests/test_fuzz.py -s -p no:cacheprovider

bench: kernels
	$(PY) bench/run.py --out docs/benchmarks.md

# RUS paper Table I: best constant sweep height per cylinder radius, and the score at 26.5 cm.
table1: setup
	SURFCLI=$(SURFCLI) WORKERS=$(WORKERS) bash recipes/table1.sh runs/table1

# The sweeps-to-target study (3 shapes x 5 seeds x {CEM, BO}) on a local Dask cluster of
# WORKERS processes, or on a running scheduler with SCHEDULER=tcp://host:8786 (docs/batch.md).
WORKERS ?= 2
study-sweeps: setup
	SURFCLI=$(SURFCLI) PY=$(PY) WORKERS=$(WORKERS) SCHEDULER=$(SCHEDULER) bash recipes/study_sweeps.sh runs/sweeps

# RUS paper Table II in simulation (recipes/usplan_table2.csv: 3 reconstructions x 2 legs x
# 5 seeds) and the NBV rig x phantom study (recipes/nbv_rigs.csv), as batches.
table2: setup
	SURFCLI=$(SURFCLI) PY=$(PY) WORKERS=$(WORKERS) SCHEDULER=$(SCHEDULER) bash recipes/usplan_table2.sh runs/table2

study-nbv: setup
	SURFCLI=$(SURFCLI) PY=$(PY) WORKERS=$(WORKERS) SCHEDULER=$(SCHEDULER) bash recipes/nbv_rigs.sh runs/nbv_rigs

sample-data: setup
	bash recipes/sample_data.sh

clean:
	rm -rf runs .pytest_cache
