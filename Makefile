# The two commands of the README. Each creates .venv and installs into it when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast clean browser

$(STAMP): pyproject.toml constraints.txt Makefile
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU build of torch first (pinned; an unpinned torch pulls a multi-GB CUDA build).
	$(PY) -m pip install -q --no-compile torch==2.13.0
	# Every other package at the version the suite passed with (constraints.txt).
	$(PY) -m pip install -q --no-compile -c constraints.txt -e '.[test]'
	# Depth Anything 3 (the paper's depth encoder) without its declared dependencies (pyproject.toml).
	$(PY) -m pip install -q --no-compile --no-deps -c constraints.txt depth-anything-3==0.1.1
	# openpi's client (tests/test_serve.py drives the openpi route with it) without its declared
	# dependencies: its metadata pins numpy<2; what it imports is installed already (pyproject.toml).
	$(PY) -m pip install -q --no-compile --no-deps openpi-client==0.1.2
	# The bytecode of every installed module, on every core (pip compiles one file at a time: 124 s
	# against 95 s for the whole install on 2 cores). Where PYTHONDONTWRITEBYTECODE is set, no import
	# writes it. A file written for a newer Python (torch's py312 test helper) fails here as under pip.
	$(PY) -m compileall -qq -j 0 $(VENV)/lib || true
	touch $(STAMP)

demo: $(STAMP)
	$(PY) jobs/demo.py --config tiny --out runs/demo

# The environment and the browser are installed side by side (two makes: -j 2).
test:
	@$(MAKE) --no-print-directory -j 2 $(STAMP) browser
	$(PY) -m pytest -q --durations=15 tests

# Everyday work: the tests that build nothing expensive (no dataset, model, cluster or server;
# conftest.py marks the others `slow`). Not CI's command: `make test` runs everything.
test-fast: $(STAMP)
	$(PY) -m pytest -q --durations=10 -m "not slow" tests

# The serving page's test drives a real headless Chromium (Debian's chromium-headless-shell).
browser:
	@command -v chromium-headless-shell >/dev/null || command -v chromium >/dev/null || \
		{ apt-get update -qq && apt-get install -y -qq chromium-headless-shell >/dev/null; } || \
		echo "could not install chromium-headless-shell: tests/test_serve.py's page test will fail"

clean:
	rm -rf runs .pytest_cache
