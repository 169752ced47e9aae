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

# the main job on the embedded default: a short MetaTune training, then the Table II grid
# (one seed, 5 s flights) for the trained policy against the default gains on the
# higher-fidelity evaluation plant. Outputs under outputs/quick/.
RUN ?= outputs/quick
train: install
	$(PY) train.py experiment=quick hydra.run.dir=$(RUN)/train
	$(PY) evaluate.py policy=$(RUN)/train/artefact.pt grid.seeds=1 grid.duration=5 hydra.run.dir=$(RUN)/eval

clean:
	rm -rf $(VENV) outputs multirun
