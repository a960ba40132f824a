# Two entry points for a fresh machine: `make repro` and `make test` (see README.md).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export PYOPENGL_PLATFORM ?= egl
# Stage commands say `python`: it must be the venv's.
export PATH := $(abspath $(VENV))/bin:$(PATH)

.PHONY: setup repro test bench clean-venv

setup: $(STAMP)
	@bash scripts/system-deps.sh

# Reinstall only when the dependency declarations change.
$(STAMP): pyproject.toml constraints.txt
	@bash scripts/system-deps.sh
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q -c constraints.txt -e ".[dev,ray]"
	@touch $@

repro: setup
	$(VENV)/bin/dvc repro
	$(PY) scripts/scoreboard.py

test: setup
	$(PY) -m pytest -q

bench: setup
	@mkdir -p metrics
	@set -e; for b in bench/*.py; do echo "== $$b"; $(PY) $$b; done

clean-venv:
	rm -rf $(VENV)
