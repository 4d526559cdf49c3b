# Two commands on a fresh machine: `make demo` and `make test` (see README).
# Every dependency is installed here, pinned in requirements.lock; nothing is installed by hand.

PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp

.PHONY: all venv demo test lint format model bench clean

all: test

venv: $(STAMP)

# torch==2.13.0 is the CPU build; a GPU user installs a CUDA build first (README, "GPU").
$(STAMP): requirements.lock setup.py
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/spherevlad demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

test: lint
	$(PY) -m pytest -q --durations=15 test

model: $(STAMP)
	$(VENV)/bin/spherevlad train-default --config config/default_model.yaml

bench: $(STAMP)
	for f in bench/*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) build install log .pytest_cache .ruff_cache
