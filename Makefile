# The two commands of the README. Each creates .venv and installs into it when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test clean

$(STAMP): pyproject.toml Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch first (pinned; an unpinned torch pulls a multi-GB CUDA build).
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	# Depth Anything 3 (the paper's depth encoder) without its declared dependencies (pyproject.toml).
	$(PY) -m pip install -q --no-deps depth-anything-3==0.1.1
	touch $(STAMP)

demo: $(STAMP)
	$(PY) jobs/demo.py --config tiny --out runs/demo

test: $(STAMP)
	$(PY) -m pytest -q tests

clean:
	rm -rf runs .pytest_cache
