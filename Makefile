VENV ?= .venv
# Python caches compiled modules, and pytest its rewritten test modules, in __pycache__ (git ignores
# it): where the environment sets PYTHONDONTWRITEBYTECODE, every pytest worker and every CLI
# subprocess of every run would compile them again (3 s of each worker's start here).
unexport PYTHONDONTWRITEBYTECODE
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-fast test-memorise bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh
	VENV=$(VENV) ./scripts/setup.sh
	touch $(STAMP)

# The main job on the embedded default data.
demo: setup
	$(BIN)/light-hoi augment data_manifests/demo.yaml
	$(BIN)/light-hoi validate out/demo
	$(BIN)/light-hoi info out/demo

# Two pytest workers (pytest-xdist), each test file on one worker (its module fixtures built
# once), in the order tests/conftest.py gives them (file_order: the longest first, with a quick
# file behind it on its worker); each worker's torch and BLAS use one thread. TEST_JOBS=1 runs in this one process.
TEST_JOBS ?= 2
PYTEST := $(BIN)/python -m pytest $(if $(filter 1,$(TEST_JOBS)),,-n $(TEST_JOBS) --dist loadfile --no-loadscope-reorder)

test: setup
	$(PYTEST)

# the edit loop: everything but the tests marked slow (flow builds, browser, training subprocesses)
test-fast: setup
	$(PYTEST) -m "not slow"

# issue 30's memorisation run alone (about 6 minutes; `make test` runs it too, first)
test-memorise: setup
	$(BIN)/python -m pytest tests/light_model/test_memorise.py

bench: setup
	$(BIN)/python benchmarks/bench_shards.py

clean:
	rm -rf out .pytest_cache
