# Set-up and entry points. Every target creates the virtual environment itself.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv run vision test benchmark swingup imitation lint format clean

$(STAMP): requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

## The main job: the cart-pole reproduction with its embedded default config.
run: $(STAMP)
	$(PY) scripts/cartpole_fo.py

## The partially observable (camera) cart-pole reproduction.
vision: $(STAMP)
	$(PY) scripts/cartpole_vision.py

imitation: $(STAMP)
	$(PY) scripts/imitation.py

swingup: $(STAMP)
	$(PY) scripts/swingup.py

## The test suite (what CI runs).
test: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest -q

benchmark: $(STAMP)
	$(PY) scripts/benchmark.py

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

clean:
	rm -rf $(VENV) results
