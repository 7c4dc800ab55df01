# Every target builds or refreshes the local virtual environment by itself.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: train test test-all bench venv clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

## Main job: the built-in default run (no downloads, no services).
train: $(STAMP)
	$(PY) scripts/demo.py

## The test suite (what CI runs); `make test-all` adds the tests marked slow.
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(PY) -m pytest -q

## Inference benchmark against peers (installs the `bench` extra).
bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,bench]'
	$(PY) scripts/bench_inference.py

clean:
	rm -rf $(VENV) .pytest_cache
