# Two commands do all the set-up on a fresh machine (see README):
#   make demo   the main job
#   make test   the test suite
# Both create .venv and install the project into it on first use.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-train-dev-ray
DEMO_DATA ?= data/demo

.PHONY: setup demo test test-fast lint data data-test-realistic data-train-cam clean container-check

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[train,dev,ray,openvino]"
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# Lint (ruff, rules in pyproject.toml), formatting check and type check (mypy); .ci/run calls it.
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

# The fast subset: core, runtime, api, service and client tests on the BASE install (no torch,
# pybullet, OpenCV, scipy or Ray) in its own venv, .venv-fast (README, "Tests").
FAST_VENV ?= .venv-fast
FAST_STAMP := $(FAST_VENV)/.installed-test
FAST_TESTS := tests/test_camera.py tests/test_rotations.py tests/test_preprocess.py tests/test_metrics.py \
	tests/test_eval_exact.py tests/test_icp.py tests/test_hypotheses.py tests/test_ply.py tests/test_mesh_sampling.py \
	tests/test_imageio_codecs.py tests/test_layering.py tests/test_api_contract.py \
	tests/test_service_units.py tests/test_service_routes.py tests/test_service_limits.py

$(FAST_STAMP): pyproject.toml
	$(PYTHON) -m venv $(FAST_VENV)
	$(FAST_VENV)/bin/python -m pip install --quiet --disable-pip-version-check -e ".[test]"
	touch $(FAST_STAMP)

test-fast: $(FAST_STAMP)
	$(FAST_VENV)/bin/python -m pytest -q -p no:cacheprovider $(FAST_TESTS)

# The main job: serve the bundled demo model (artifacts/demo) and query it with rendered frames.
demo: $(STAMP)
	$(PY) -m dclpose.clients.demo

# The demo training and test splits (see README for the times measured here).
data: $(STAMP)
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split train --scenes 400 --frames-per-scene 10 --color-jitter 0.15
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split val --scenes 20 --frames-per-scene 5
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split test --scenes 40 --frames-per-scene 5 --seed 1

# Realistic test splits, 40 scenes x 5 frames like test, each with its own seed (README, "Synthetic
# data"): a depth sensor's noise, a segmenter's masks (exact ones in mask_visib_gt/), other cameras.
# Not part of `make data`.
data-test-realistic: $(STAMP)
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split test_noisy --scenes 40 --frames-per-scene 5 --seed 11 --depth-noise sensor
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split test_masks --scenes 40 --frames-per-scene 5 --seed 12 --mask-noise
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split test_cam --scenes 40 --frames-per-scene 5 --seed 13 --camera-variety

# A training split with varied intrinsics, resolutions and distances (pairs with test_cam). Not part of `make data`.
data-train-cam: $(STAMP)
	$(PY) -m dclpose.synth.cli --out $(DEMO_DATA) --split train_cam --scenes 100 --frames-per-scene 10 --seed 14 --camera-variety --color-jitter 0.15

# Builds the service image with buildah, runs it on 127.0.0.1 and checks its poses (deploy/README.md).
container-check: $(STAMP)
	bash deploy/container_check.sh

clean:
	rm -rf $(VENV) $(FAST_VENV) .pytest_cache
