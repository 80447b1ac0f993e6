# The two commands: `make demo` (build the venv, install, run the demo, save a recording) and
# `make test` (the same venv plus test tools, then lint and the whole test suite). `make test-fast`
# is the edit-test loop: the suite without the tests marked slow or browser, no lint.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
CORE := $(VENV)/.core-installed
DEV := $(VENV)/.dev-installed
PYTEST_ARGS ?=

.PHONY: demo test test-fast lint format bench clean

$(CORE): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# The core needs OpenCV's plain build. The contrib build (RLOF, CSRT: the `baselines` extra,
	# which `make` never installs) provides the same cv2 module: where it is installed (a venv made
	# before the core went back to the plain build), both builds are removed, since removing the
	# contrib one alone deletes the files they share, and the install below brings the plain one.
	if $(PIP) show --quiet opencv-contrib-python-headless 2>/dev/null; then \
	  $(PIP) uninstall --quiet --yes opencv-contrib-python-headless opencv-python-headless; fi
	$(PIP) install --quiet -e .
	touch $@

# torch only for the learned-tracker adapter tests: the CPU build, pinned, installed first so
# nothing pulls a CUDA build.
$(DEV): $(CORE)
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e ".[dev,browser,batch]"
	touch $@

demo: $(CORE)
	$(VENV)/bin/tt-viz demo --out out/demo --save recordings/demo.rrd
	@echo
	@echo "(a copy is in recordings/demo.rrd; on a headless machine add --web to replay)"

lint: $(DEV)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# The tests run on PYTEST_WORKERS processes (pytest-xdist; the tests are independent), the
# browser tests after them on one, so that their timing budgets are not shared with the rest.
# pytest's exit code 5 (no tests collected) is a failure here, in each run.
PYTEST_WORKERS ?= 2
PYTEST_RUN = rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; [ $$rc -eq 0 ] || exit $$rc

test: lint
	$(PY) -m pytest -n $(PYTEST_WORKERS) -m "not browser" $(PYTEST_ARGS); $(PYTEST_RUN)
	$(PY) -m pytest -m browser $(PYTEST_ARGS); $(PYTEST_RUN)

test-fast: $(DEV)
	$(PY) -m pytest -n $(PYTEST_WORKERS) -m "not slow and not browser" $(PYTEST_ARGS); $(PYTEST_RUN)

format: $(DEV)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

bench: $(DEV)
	for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
