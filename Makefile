# Two commands do all the set-up on a fresh machine (see README):
#   make demo   the main job
#   make test   the test suite
# Both create .venv and install the project into it on first use.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-train-dev-ray
DEMO_DATA ?= data/demo

.PHONY: setup demo test data clean container-check

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[train,dev,ray]"
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# The main job: serve the bundled demo model (artifacts/demo) and query it with rendered frames.
demo: $(STAMP)
	$(PY) -m clients.demo

# The demo training and test splits (see README for the times measured here).
data: $(STAMP)
	$(PY) -m synth.cli --out $(DEMO_DATA) --split train --scenes 400 --frames-per-scene 10 --color-jitter 0.15
	$(PY) -m synth.cli --out $(DEMO_DATA) --split val --scenes 20 --frames-per-scene 5
	$(PY) -m synth.cli --out $(DEMO_DATA) --split test --scenes 40 --frames-per-scene 5 --seed 1

# Builds the service image with buildah, runs it on 127.0.0.1 and checks its poses (deploy/README.md).
container-check: $(STAMP)
	bash deploy/container_check.sh

clean:
	rm -rf $(VENV) .pytest_cache
