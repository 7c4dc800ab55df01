# Every target builds or refreshes the local virtual environment by itself.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: run demo train docs test test-all lint bench venv clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

## Main job: the paper's indoor experiment end to end (simulate, train, decode, score).
run: $(STAMP)
	$(PY) scripts/recognize.py experiment=indoor

## The generated docs sections (docs/*.md) from the newest run folder of each under outputs/
## (or from given ones: make docs RUNS="outputs/recognize/indoor/<run> ...").
RUNS ?=
docs: $(STAMP)
	$(PY) scripts/report.py $(if $(RUNS),$(RUNS),--latest outputs)

## Sample from a left-right HMM2 and decode it.
demo: $(STAMP)
	$(PY) scripts/demo.py

## Train HMM2s with Lightning + Hydra on the default data (TensorBoard logs, checkpoint).
train: $(STAMP)
	$(PY) scripts/train.py

## The test suite (what CI runs): lint, the layers' import contracts, then the tests;
## `make test-all` adds the tests marked slow.
test: $(STAMP) lint
	$(PY) -m pytest -q -m "not slow"

## ruff (pyflakes and likely-bug rules, and the formatting), import-linter (the layer contracts in pyproject.toml).
lint: $(STAMP)
	$(VENV)/bin/ruff check hmm2torch scripts tests
	$(VENV)/bin/ruff format --check hmm2torch scripts tests
	$(VENV)/bin/lint-imports

test-all: $(STAMP)
	$(PY) -m pytest -q

## Inference benchmark against peers (installs the `bench` extra).
bench: $(STAMP)
	$(PY) -m pip install -q -c constraints.txt -e '.[dev,bench]'
	$(PY) scripts/bench_inference.py

clean:
	rm -rf $(VENV) .pytest_cache
