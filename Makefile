# Two entry points, each sets up the virtual environment it needs on a fresh machine:
#   make demo   installs everything and runs the main job on the embedded default
#   make test   installs everything and runs the test suite
VENV ?= .venv
PY := $(VENV)/bin/python
export MUJOCO_GL ?= egl

.PHONY: demo test lint bench clean

$(VENV)/.installed: pyproject.toml
	python3 -m venv $(VENV)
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
