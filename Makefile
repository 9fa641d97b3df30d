# bfm: make setup | demo | test | bench | lint
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
GL_PKGS := libosmesa6 libegl1 libegl-mesa0 libgl1-mesa-dri
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= $(MUJOCO_GL)

.PHONY: setup demo test bench lint gl-packages test-packages

setup: gl-packages $(VENV)/.installed
	@$(PY) -m perception.warm

# Debian packages for offscreen OpenGL, installed only when missing and when we are root.
gl-packages:
	@missing=""; for p in $(GL_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then echo "installing$$missing"; \
	    (apt-get install -y -q $$missing || (apt-get update -q && apt-get install -y -q $$missing)) >/dev/null; \
	  else echo "warning: missing Debian packages$$missing (run as root or install them)"; fi; \
	fi

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	@touch $@

demo: setup
	$(VENV)/bin/bfm bench --scenarios default --out runs/demo/report

# headless Chromium for the page test (tests/e2e/test_view_chromium.py); skipped when not root
test-packages:
	@if ! command -v chromium >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then echo "installing chromium"; \
	  (apt-get install -y -q chromium || (apt-get update -q && apt-get install -y -q chromium)) >/dev/null; fi

test: setup test-packages
	$(PY) -m pytest -q tests

bench: setup
	$(PY) -m sim.bench --out runs/bench --frames 60 --repeats 3
	$(VENV)/bin/bfm bench --scenarios default convoy urban air-threat --out runs/bench/report
	$(PY) -m eval.tune_priors $$(ls -d runs/cache/*/ | head -4) --json runs/bench/tune_priors.json
	$(PY) -m eval.slam_bench --scenario endurance --out runs/bench/slam --quiet
	@if [ -f assets/models/seg-cpu-small.pt ] && [ -d runs/data/train-v1 ]; then \
	  $(PY) -m eval.priors_bench --data runs/data/train-v1 --weights assets/models/seg-cpu-small.pt \
	    --seqs $$(ls -d runs/cache/*/ | head -4) --out runs/bench; \
	else echo "priors benchmark skipped: needs assets/models/seg-cpu-small.pt and runs/data/train-v1 (bfm dataset)"; fi

lint: setup
	$(VENV)/bin/ruff check sim perception eval tests
	$(VENV)/bin/ruff format --check sim perception eval tests
