# The README's whole set-up: `make test` and `make demo` (`make test-fast` for a quick answer).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-fast demo bench

# torch==2.13.0 first: it is the CPU build on this kind of machine; any other
# spelling of torch pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e ".[torch,test]"
	touch $(STAMP)

# pytest-xdist workers, one test file each at a time (a file's fixtures are
# built once). XLA compiles on one thread, so two workers use 2 cores where one
# used ~1.3; `make test WORKERS=0` runs in this process only.
WORKERS ?= 2
XDIST := $(if $(filter 0,$(WORKERS)),,-n $(WORKERS) --dist loadfile)

# Every test (CI's command). pytest exits non-zero, 5, when it collects
# nothing, so a selection that matches no test fails the target too.
test: $(STAMP)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -q $(XDIST) tests

# All but the `slow` tests (tests/conftest.py).
test-fast: $(STAMP)
	HF_HUB_OFFLINE=1 $(BIN)/python -m pytest -q $(XDIST) -m "not slow" tests

demo: $(STAMP)
	@if [ -f demo.sh ]; then bash demo.sh; else echo "make demo: the demo is not built yet (see the demo issue)"; exit 1; fi

bench: $(STAMP)
	HF_HUB_OFFLINE=1 $(BIN)/python bench/run_all.py
