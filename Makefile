# The two commands a newcomer needs (README):
#   make train   install into .venv, train a tuned fixed-gain baseline and a MetaTune policy, evaluate both
#   make test    install into .venv and run the test suite
# torch is the CPU build here; GPU users see README "Running on a GPU".
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
TORCH  ?= torch==2.13.0
# PyPI's torch for Linux is the CUDA build (with ~20 nvidia-* packages, GBs); PyTorch's CPU
# index serves torch==2.13.0+cpu, which satisfies the pin and, as a higher version than
# PyPI's 2.13.0 (a local label sorts after), is what pip picks. It is searched *besides*
# pip's own configuration (--extra-index-url), so where it cannot be reached pip warns,
# retries and goes on with what it can reach (a local CPU wheel, a mirror). Only torch
# itself comes from there (--no-deps); its dependencies come the usual way.
# TORCH_INDEX= (empty): pip's configuration alone.
TORCH_INDEX ?= https://download.pytorch.org/whl/cpu

.PHONY: install test train paper clean hil

$(VENV)/.installed: setup.py
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q --no-deps $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) "$(TORCH)"
	$(PY) -m pip install -q "$(TORCH)"
	$(PY) -c 'import torch; c = torch.version.cuda; print("torch", torch.__version__, \
		f"(CUDA {c} build: not the CPU one; see README, Running on a GPU)" if c else "(CPU build)")'
	$(PY) -m pip install -q -e ".[dev]"
	touch $@

install: $(VENV)/.installed

# two pytest workers (pytest-xdist): the suite's cost is mostly single-threaded (CLI subprocesses,
# UDP flights against the peer, kernel builds), so on two cores it takes ~19 min instead of ~22,
# and on a busy machine it keeps its share of the cores. PYTEST_WORKERS=0 runs it in one process.
PYTEST_WORKERS ?= 2
test: install
	$(PY) -m pytest -q -n $(PYTEST_WORKERS) tests

# the main job on the embedded default, the paper's protocol in small: an adj_fixed baseline
# and a MetaTune policy trained on the same task distribution (the training model with
# latency, rotor limits, drag and domain randomisation), then the Table II grid (one seed,
# 10 s flights) of the policy against that tuned baseline on the higher-fidelity
# evaluation plant, which neither saw. Outputs under outputs/quick/ (replaced on a rerun).
RUN ?= outputs/quick
train: install
	$(PY) train.py experiment=quick_fixed trainer.overwrite=true hydra.run.dir=$(RUN)/baseline
	$(PY) train.py experiment=quick trainer.overwrite=true policy.init_from=$(RUN)/baseline/artefact.pt \
		hydra.run.dir=$(RUN)/policy
	$(PY) evaluate.py baseline=$(RUN)/baseline/artefact.pt policy=$(RUN)/policy/artefact.pt grid.seeds=1 \
		hydra.run.dir=$(RUN)/eval

# the full result (experiment=paper): both trainings, then the full grid with 3 seeds
PAPER ?= outputs/paper
paper: install
	$(PY) train.py experiment=paper_fixed trainer.overwrite=true hydra.run.dir=$(PAPER)/baseline
	$(PY) train.py experiment=paper trainer.overwrite=true policy.init_from=$(PAPER)/baseline/artefact.pt \
		hydra.run.dir=$(PAPER)/policy
	$(PY) evaluate.py baseline=$(PAPER)/baseline/artefact.pt policy=$(PAPER)/policy/artefact.pt \
		hydra.run.dir=$(PAPER)/eval

# Table II on PX4 SITL: the baseline and the policy trained with PX4's rate loop in the model
# (experiment=px4_fixed / px4), then baseline, policy and PX4's stock controller on the full grid
# (python -m px4_bridge.hil; builds and starts the SITL, stops it at the end). PX4=<v1.16 checkout>
HIL ?= outputs/px4
hil: install
	@test -n "$(PX4)" || { echo "make hil needs PX4=<PX4-Autopilot v1.16 checkout> (python -m px4_bridge.sitl checkout)"; exit 2; }
	$(PY) train.py experiment=px4_fixed trainer.overwrite=true hydra.run.dir=$(HIL)/baseline
	$(PY) train.py experiment=px4 trainer.overwrite=true policy.init_from=$(HIL)/baseline/artefact.pt \
		hydra.run.dir=$(HIL)/policy
	$(PY) -m px4_bridge.hil --px4 $(PX4) --baseline $(HIL)/baseline/artefact.pt \
		--policy $(HIL)/policy/artefact.pt --logs $(HIL)/hil/logs --out $(HIL)/hil

clean:
	rm -rf $(VENV) outputs multirun
