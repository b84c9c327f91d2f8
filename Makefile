# Two entry points, each sets up the virtual environment it needs on a fresh machine:
#   make demo   installs everything and runs the main job on the embedded default
#   make test   installs everything and runs the test suite
VENV ?= .venv
override PYTHON := $(or $(strip $(PYTHON)),python3)
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: demo test lint bench clean

$(VENV)/.installed: pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else "hotstick needs Python 3.11; $(PYTHON) is " + sys.version.split()[0] + ": make ... PYTHON=python3.11")'
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[train,cluster,dev]'
	touch $@

demo: $(VENV)/.installed
	$(VENV)/bin/hotstick demo --out runs/demo

test: $(VENV)/.installed
	$(PY) -m pytest -n 2 -q

lint: $(VENV)/.installed
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

bench: $(VENV)/.installed
	$(VENV)/bin/hotstick bench all --json bench

clean:
	rm -rf $(VENV) runs .pytest_cache
