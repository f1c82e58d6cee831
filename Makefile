# Two entry points for a fresh machine with Python 3.11 and pip:
#   make lab    installs the lab into .venv and opens JupyterLab on the notebooks
#   make test   installs the lab into .venv (and Debian's chromium for the browser test) and runs the whole test suite (smoke profile)
#   make assignments  builds student notebooks and autograders from the lessons into assignments/ (offline)
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
# Headless rendering everywhere; the test suite runs the smoke profile, with viewers replaced by static previews.
export MUJOCO_GL ?= egl

.PHONY: install lab test browser assignments clean

install: $(STAMP)

$(STAMP): environment.txt pyproject.toml
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), f"the lab needs Python 3.11, found {sys.version.split()[0]}; run make PYTHON=/path/to/python3.11"'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --disable-pip-version-check -q -r environment.txt
	$(BIN)/python -m pip install --disable-pip-version-check -q --no-deps -e .
	@# Rerun's documented opt-out of its usage statistics (the viewers send them; `rerun analytics details` says what)
	$(BIN)/rerun analytics disable >/dev/null || echo "could not switch Rerun's usage statistics off: run '$(BIN)/rerun analytics disable'"
	@# JupyterLab's documented switch for its news and update prompt (the plugin that asks "Would you like to get notified
	@# about official Jupyter news?"); written into the virtual environment, not the user's settings
	$(BIN)/jupyter labextension disable --level=sys_prefix "@jupyterlab/apputils-extension:announcements" >/dev/null 2>&1 || echo "could not switch JupyterLab's news prompt off"
	@touch $@

# Rooted at the checkout, so runs/ (recordings, datasets) and assets/ are in the file browser; opens on lesson 01.
# --allow-root only when started as root (containers), where JupyterLab refuses to start without it.
# jupyter_server_config.json: the lab's pages may connect only to the Jupyter server itself (the live Rerun viewer's
# data comes through the widget's channel), so nothing else is reached from the browser; no news, update checks or
# extension searches on PyPI.
LAB_FLAGS ?= --ServerApp.root_dir=$(CURDIR) --config=$(CURDIR)/jupyter_server_config.json $(if $(filter 0,$(shell id -u)),--allow-root)

lab: install
	$(BIN)/jupyter lab $(LAB_FLAGS) notebooks/01_likelihood_mismatch_and_regret.ipynb

# Debian's Chromium for the browser tests (Playwright from environment.txt drives it); installed once, when missing.
SUDO := $(if $(filter 0,$(shell id -u)),,sudo)

browser:
	@command -v chromium >/dev/null 2>&1 || { echo "installing Debian's chromium for the browser tests"; \
		$(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium >/dev/null \
		|| echo "could not install chromium (apt-get failed): tests/test_browser.py will fail; install it by hand"; }

# Two phases: everything but the browser tests spread over the cores (pytest-xdist, tests/conftest.py says how), then
# the browser tests alone, since a page's WebGL viewer drawn in software falls behind when another test shares its core.
test: install browser
	LAB_PROFILE=smoke LAB_HEADLESS=1 $(BIN)/python -m pytest -n auto --ignore=tests/test_browser.py
	LAB_PROFILE=smoke LAB_HEADLESS=1 $(BIN)/python -m pytest tests/test_browser.py

assignments: install
	$(BIN)/python -m labcore assignments build --out assignments

clean:
	rm -rf $(VENV)
