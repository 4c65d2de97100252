# The two commands of the README's quick start: `make demo` and `make test`.
# Both create the virtual environment (.venv) from the pinned lock on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-$(shell cat requirements.lock pyproject.toml | sha256sum | cut -c1-12)
# The optional Airflow extra (dags/): installed for `make test` unless SCPIPE_SKIP_AIRFLOW is set.
AIRFLOW_STAMP := $(VENV)/.airflow-$(shell cat requirements-airflow.lock | sha256sum | cut -c1-12)
ifeq ($(SCPIPE_SKIP_AIRFLOW),)
UNIT_DEPS := $(AIRFLOW_STAMP)
endif
DEMO_OUT ?= demo-out

.PHONY: venv airflow demo test lint typecheck unit unit-fast bench clean

$(STAMP): requirements.lock pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.lock
	$(BIN)/python -m pip install -q --no-deps -e .
	rm -f $(VENV)/.installed-* && touch $(STAMP)

$(AIRFLOW_STAMP): $(STAMP) requirements-airflow.lock
	$(BIN)/python -m pip install -q -r requirements-airflow.lock
	rm -f $(VENV)/.airflow-* && touch $(AIRFLOW_STAMP)

venv: $(STAMP)

airflow: $(AIRFLOW_STAMP)

demo: $(STAMP)
	$(BIN)/scpipe demo --out $(DEMO_OUT)

lint: $(STAMP)
	$(BIN)/ruff check scpipeline tests benchmarks dags
	$(BIN)/ruff format --check scpipeline tests benchmarks dags
	$(BIN)/lint-imports

typecheck: $(STAMP)
	$(BIN)/mypy

# With PYTHONDONTWRITEBYTECODE set (some images set it) nothing caches bytecode, and each
# pytest worker rewrites the asserts of every test module on every run (7-8 s of each
# worker's start, measured). The tests run with Python's default, bytecode cached in
# __pycache__, so a run after the first collects in half the time (tests/conftest.py makes
# `-n 2` distribute by work stealing).
PYTEST := env -u PYTHONDONTWRITEBYTECODE $(BIN)/python -m pytest -q -n 2

unit: $(STAMP) $(UNIT_DEPS)
	$(PYTEST)

# The tests without the long end-to-end runs marked `slow` (pytest -m "not slow"), for a
# quick check while editing; `make test` and `make unit` run every test.
unit-fast: $(STAMP) $(UNIT_DEPS)
	$(PYTEST) -m "not slow"

test: lint typecheck unit

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py

clean:
	rm -rf $(VENV) $(DEMO_OUT)
