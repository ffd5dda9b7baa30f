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

.PHONY: quickstart test lint docs system-deps venv venv-quickstart clean

# What `make quickstart` installs (pyproject's `quickstart` extra): the built-in benchmark's simulator, the text tower,
# the policy and serving. LIBERO (about 600 MB of assets in the `libero` extra), the cluster launchers and the test
# tools come with `make test`.
QUICKSTART_EXTRAS := quickstart
TEST_EXTRAS := all,cluster,dev

system-deps: $(VENV)/.system-deps
$(VENV)/.system-deps:
	$(SUDO) apt-get update
	DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y --no-install-recommends $(APT_PACKAGES)
	@# Python 3.11 with its venv module, from apt where the machine has none
	command -v $(PYTHON) >/dev/null && $(PYTHON) -c "import venv, ensurepip" 2>/dev/null || \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y --no-install-recommends python3.11 python3.11-venv
	mkdir -p $(VENV) && touch $@

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip

venv: $(VENV)/.installed
$(VENV)/.installed: pyproject.toml | $(PY)
	$(PY) -m pip install -e ".[$(TEST_EXTRAS)]"
	touch $@ $(VENV)/.installed-quickstart

venv-quickstart: $(VENV)/.installed-quickstart
$(VENV)/.installed-quickstart: pyproject.toml | $(PY)
	$(PY) -m pip install -e ".[$(QUICKSTART_EXTRAS)]"
	touch $@

quickstart: system-deps venv-quickstart
	$(VENV)/bin/robomutual quickstart $(ARGS)

# The suite runs on every core: each test pins torch to one thread (tests/conftest.py), so one worker per core
# took a 2-core machine's suite from about 28 to 16.5 min (README, Development). `--dist loadfile` keeps a file's module fixtures on one worker (built once).
PYTEST_ARGS ?= -n auto --dist loadfile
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
