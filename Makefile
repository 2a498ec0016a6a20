# Two entry points: `make demo` and `make test`; each sets up .venv on first use from the lock file
# requirements/test.txt (CPython 3.11 on Linux x86-64, every version and hash pinned; `make lock`
# regenerates it from pyproject.toml).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
LOCK := requirements/test.txt
UV_VERSION := 0.13.15

.PHONY: demo test test-fast typecheck lint bench install lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): $(BIN)/python pyproject.toml $(LOCK)
	$(BIN)/python -m pip install --quiet --require-hashes -r $(LOCK)
	$(BIN)/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

install: $(STAMP)

# The lock: every extra and the test tools, resolved for Python 3.11, with hashes.
lock: $(BIN)/python
	$(BIN)/python -m pip install --quiet "uv==$(UV_VERSION)"
	$(BIN)/uv pip compile pyproject.toml requirements/build.in --extra test --generate-hashes \
		--python-version 3.11 --quiet -o $(LOCK)

demo: $(STAMP)
	$(BIN)/vservo compare --suite standard --out reports/standard

test: $(STAMP)
	$(BIN)/ruff check src tests $(wildcard benchmarks)
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

typecheck: $(STAMP)
	$(BIN)/mypy src/vservo

bench: $(STAMP)
	$(BIN)/vservo bench

lint: $(STAMP)
	$(BIN)/ruff check src tests $(wildcard benchmarks)
	$(BIN)/lint-imports

clean:
	rm -rf $(VENV) build src/*.egg-info
