# The two commands a newcomer needs (README):
#   make train   install into .venv, run a short MetaTune training on the embedded default and evaluate it
#   make test    install into .venv and run the test suite
# torch is pinned to the CPU build here; GPU users see README "Running on a GPU".
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
TORCH  ?= torch==2.13.0

.PHONY: install test train bench clean

$(VENV)/.installed: setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

test: install
	$(PY) -m pytest -q tests

train: install
	$(PY) benchmarks/nominal_tracking.py --quick

clean:
	rm -rf $(VENV) outputs multirun
