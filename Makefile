# Set-up and entry points. Every target creates the virtual environment itself.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv run vision test benchmark picture reliability swingup imitation recovery drive-expert results format clean

$(STAMP): requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

## The main job: the cart-pole reproduction with its embedded default config.
run: $(STAMP)
	$(VENV)/bin/safe-mpc-cartpole-state

## The partially observable (camera) cart-pole reproduction.
vision: $(STAMP)
	$(VENV)/bin/safe-mpc-cartpole-vision

imitation: $(STAMP)
	$(VENV)/bin/safe-mpc-imitation

swingup: $(STAMP)
	$(VENV)/bin/safe-mpc-swingup

## The expert alone after told plant changes: does the safety net hold?
recovery: $(STAMP)
	$(VENV)/bin/safe-mpc-expert-recovery

## The driving expert: SSGP identification, then MPC-DDP laps of the oval (results/driving/expert).
drive-expert: $(STAMP)
	$(PY) -m diagrams.experiments.drive_expert

## The test suite (what CI runs).
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -q

## docs/results.md, generated from results/*/metrics.json (never edited by hand).
results: $(STAMP)
	$(VENV)/bin/safe-mpc-results --results results --output docs/results.md --keep-missing

benchmark: $(STAMP)
	$(VENV)/bin/safe-mpc-benchmark

# The README's picture of the hybrid loop (the SVG needs Graphviz's dot: apt-get install graphviz).
picture: $(STAMP)
	$(VENV)/bin/safe-mpc-cartpole-state --graphviz docs/images/hybrid_loop.dot

# Reliability figures: 20,000 rollouts through one pool with memory sampled (about 10 minutes),
# and kill -9 at 10 moments of the main job's tiny config, each resumed and compared.
reliability: $(STAMP)
	$(PY) scripts/soak.py --rollouts 20000 --output results/reliability/soak.json
	$(PY) scripts/kill_resume.py --kills 10 --output results/reliability/kill_resume.json

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

clean:
	rm -rf $(VENV) results
