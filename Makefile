VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup demo test test-fast bench clean

setup: $(STAMP)

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh
	VENV=$(VENV) ./scripts/setup.sh
	touch $(STAMP)

# The main job on the embedded default data.
demo: setup
	$(BIN)/light-hoi augment data_manifests/demo.yaml
	$(BIN)/light-hoi validate out/demo
	$(BIN)/light-hoi info out/demo

test: setup
	$(BIN)/python -m pytest

# the edit loop: everything but the tests marked slow (flow builds, browser, training subprocesses)
test-fast: setup
	$(BIN)/python -m pytest -m "not slow"

bench: setup
	$(BIN)/python benchmarks/bench_shards.py

clean:
	rm -rf out .pytest_cache
