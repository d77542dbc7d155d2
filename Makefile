# bipform -- the two commands of the README:
#   make demo   runs the paper's example end to end (creates .venv, installs, runs)
#   make test   runs the test suite (creates .venv, installs the test extras, runs pytest)
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip -q --disable-pip-version-check
BIP    := $(VENV)/bin/bipform
PYTEST_ARGS ?=

.PHONY: demo test lint mypy mypy-tree asan bench clean venv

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

# mypy sees the package as it is installed: bipform.agents, bipform.orchestrator and
# bipform.fmus live in the top-level folders (setuptools package-dir, which mypy does not
# read), so a tree of symlinks in build/mypy puts them under bipform/ and mypy checks every
# cross-package import with its real types (none is Any)
MYPY_TREE := build/mypy

mypy-tree:
	rm -rf $(MYPY_TREE)/bipform && mkdir -p $(MYPY_TREE)/bipform
	for f in bipform/*.py; do ln -s "$(CURDIR)/$$f" $(MYPY_TREE)/bipform/; done
	for d in agents orchestrator fmus; do ln -s "$(CURDIR)/$$d" $(MYPY_TREE)/bipform/$$d; done

mypy: $(VENV)/.stamp-test mypy-tree
	cd $(MYPY_TREE) && $(CURDIR)/$(VENV)/bin/mypy --config-file $(CURDIR)/pyproject.toml -p bipform

lint: $(VENV)/.stamp-test
	$(VENV)/bin/ruff check bipform agents orchestrator fmus tests
	$(VENV)/bin/ruff format --check bipform agents orchestrator fmus tests
	$(MAKE) --no-print-directory mypy

# the C extensions (agents/peer/_wirefast.c, orchestrator/log/_logfast.c) built with ASan and
# UBSan, then their differential tests (native vs Python, random inputs) and the input checks
# of the native parts run against them; the normal builds are put back afterwards
ASAN_CFLAGS := -fsanitize=address,undefined -fno-sanitize-recover=undefined -fno-omit-frame-pointer -g
ASAN_TESTS ?= tests/test_native.py tests/test_wire.py tests/test_mcaplog.py

asan: $(VENV)/.stamp-test
	CFLAGS="$(ASAN_CFLAGS)" LDFLAGS="-fsanitize=address,undefined" $(PY) setup.py -q build_ext --inplace --force
	status=0; \
	LD_PRELOAD="$$(gcc -print-file-name=libasan.so) $$(gcc -print-file-name=libubsan.so)" \
	ASAN_OPTIONS=detect_leaks=0:abort_on_error=1 UBSAN_OPTIONS=print_stacktrace=1:halt_on_error=1 \
	$(PY) -m pytest -q -p no:cacheprovider $(ASAN_TESTS) $(PYTEST_ARGS) || status=$$?; \
	$(PY) setup.py -q build_ext --inplace --force >/dev/null; exit $$status

# make bench: the table (bench/run.py), the step period under an injected delay (paper, N24),
# run + verify at growing N (bench/scale.py; BENCH_SCALE=24,1536 BENCH_SCALE_PROCS=8 for the
# 1,536-agent run, ~1 h here) and, as root, the scaling model checked in network namespaces;
# every row lands in bench/results.json (bench/merge.py)
BENCH_ARGS ?=
BENCH_SCALE ?= 24,384
BENCH_SCALE_PROCS ?= 4
BENCH_OUT := build/bench

bench: $(VENV)/.stamp-test
	mkdir -p $(BENCH_OUT)
	$(PY) bench/run.py $(BENCH_ARGS)
	$(PY) bench/latency.py --json $(BENCH_OUT)/latency_paper.json
	$(PY) bench/latency.py --scenario N24 --json $(BENCH_OUT)/latency_N24.json
	$(PY) bench/scale.py --sizes $(BENCH_SCALE) --processes $(BENCH_SCALE_PROCS) --json $(BENCH_OUT)/scale.json
	$(PY) bench/netns_scale.py --sizes 24,96 --hosts 2 --delays 0,5 --repeat 2 --json $(BENCH_OUT)/netns.json
	$(PY) bench/merge.py bench/results.json $(BENCH_OUT)/latency_paper.json $(BENCH_OUT)/latency_N24.json $(BENCH_OUT)/scale.json $(BENCH_OUT)/netns.json

clean:
	rm -rf $(VENV) runs build .pytest_cache agents/_wirefast*.so orchestrator/_logfast*.so
