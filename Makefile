# bipform -- the two commands of the README:
#   make demo   runs the paper's example end to end (creates .venv, installs, runs)
#   make test   runs the test suite (creates .venv, installs the test extras, runs pytest)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip -q --disable-pip-version-check
BIP    := $(VENV)/bin/bipform
PYTEST_ARGS ?=

.PHONY: demo test lint bench clean venv

$(VENV)/.stamp-base: pyproject.toml setup.py agents/peer/_wirefast.c orchestrator/log/_logfast.c
	$(PYTHON) -m venv $(VENV)
	$(PIP) install -e .
	touch $@

$(VENV)/.stamp-test: $(VENV)/.stamp-base
	$(PIP) install -e '.[test,lint]'
	touch $@

venv: $(VENV)/.stamp-base

demo: $(VENV)/.stamp-test
	$(BIP) demo

test: $(VENV)/.stamp-test
	$(PY) -m pytest --durations=15 $(PYTEST_ARGS)

lint: $(VENV)/.stamp-test
	$(VENV)/bin/ruff check bipform agents orchestrator fmus tests
	$(VENV)/bin/ruff format --check bipform agents orchestrator fmus tests
	$(VENV)/bin/mypy bipform agents orchestrator fmus

bench: $(VENV)/.stamp-test
	$(PY) bench/run.py

clean:
	rm -rf $(VENV) runs build .pytest_cache agents/_wirefast*.so orchestrator/_logfast*.so
