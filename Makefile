# One-command set-up on a fresh machine. `make quickstart` and `make test` each install what they need
# (system packages, the virtual environment, the Python packages) and then run.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
# apt needs root; use sudo when we are not root and sudo exists.
SUDO := $(shell [ "$$(id -u)" -ne 0 ] && command -v sudo >/dev/null && echo sudo)
# System libraries MuJoCo needs to render off-screen on a CPU: EGL through Mesa (llvmpipe), OSMesa as the
# alternative backend, and ffmpeg-free video writing needs nothing more.
APT_PACKAGES := libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libglvnd0 libosmesa6

export HF_HUB_OFFLINE := 1
export MUJOCO_GL ?= egl

.PHONY: quickstart test lint docs system-deps venv clean

system-deps: $(VENV)/.system-deps
$(VENV)/.system-deps:
	$(SUDO) apt-get update
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y --no-install-recommends $(APT_PACKAGES)
	mkdir -p $(VENV) && touch $@

venv: $(VENV)/.installed
$(VENV)/.installed: pyproject.toml
	[ -x $(PY) ] || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e ".[all,cluster,dev]"
	touch $@

quickstart: system-deps venv
	$(VENV)/bin/robomutual quickstart $(ARGS)

test: system-deps venv
	$(PY) -m pytest $(PYTEST_ARGS)

# the docs site into site/ (the CLI reference regenerated from the configs first); `mkdocs serve` previews it
docs: venv
	$(PY) -m robomutual.cli_reference
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

lint: venv
	$(VENV)/bin/ruff check src tests benchmarks examples

clean:
	rm -rf $(VENV) outputs .pytest_cache .ruff_cache .hypothesis
