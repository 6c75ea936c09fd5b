# Two commands (README): `make demo` sets up and runs the main job on the embedded
# synthetic default; `make test` sets up and runs the tests. Both create .venv if missing.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
# "cpu" installs tensorflow-cpu; GPU users run `make setup TF_EXTRA=gpu` (tensorflow[and-cuda]).
TF_EXTRA ?= cpu
STAMP := $(VENV)/.installed-$(TF_EXTRA)
DEMO_DIR ?= runs/demo
# pytest-xdist workers for `make test` (one per CI core; each test file stays in one worker)
TEST_WORKERS ?= 2

.PHONY: setup demo test test-fast benchmark clean

$(STAMP): setup.cfg pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[$(TF_EXTRA),test]"
	@touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(PY) tools/demo.py --out $(DEMO_DIR)

test: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile --durations=15 tests

test-fast: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -n $(TEST_WORKERS) --dist loadfile -m "not large" tests

benchmark: $(STAMP)
	$(PY) tools/benchmark.py --synthetic

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
