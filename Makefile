# One command each on a fresh machine: `make demo`, `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.kdrc-installed
DEMO_OUT ?= demo-output
# pytest-xdist processes for make test (this project's machines have 2 cores)
TEST_WORKERS ?= 2

.PHONY: demo test lint bench clean venv install-check fuzz docs
# The documentation site: the docs extra in the same venv, output in docs/_build/html
DOCS_STAMP := $(VENV)/.kdrc-docs-installed
DOCS_OUT ?= docs/_build/html
SPHINXOPTS ?= -W --keep-going

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

$(DOCS_STAMP): $(STAMP) pyproject.toml
	$(BIN)/python -m pip install --quiet -e '.[dev,docs]'
	touch $(DOCS_STAMP)

# Warnings are errors; the gallery's examples (examples/gallery/) are executed.
docs: $(DOCS_STAMP)
	MPLBACKEND=Agg $(BIN)/python -m sphinx -b html $(SPHINXOPTS) docs $(DOCS_OUT)

demo: $(STAMP)
	$(BIN)/kdrc reproduce tcl --out $(DEMO_OUT) --force

# KDRC_REQUIRE_EXTRAS=1: the optional packages of the test extra (pandas, gymnasium,
# minari, ...) are installed here, so their tests fail instead of skipping without them
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/lint-imports
	KDRC_REQUIRE_EXTRAS=1 $(BIN)/python -m pytest -q -n $(TEST_WORKERS)

# The fuzzed parsers (tests/test_fuzz.py) with the long budget: about 37 000 examples,
# random (not derandomized), several minutes.  make test runs the same file with a
# small derandomized budget.
fuzz: $(STAMP)
	KDRC_FUZZ=long $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py --hypothesis-show-statistics

# The wheel in a fresh venv without extras, and the command line run as a user would.
install-check:
	PYTHON=$(PYTHON) bash .ci/install-check

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_core.py
	$(BIN)/python benchmarks/bench_scale.py --socks-venv $(CURDIR)/.bench-socks-venv

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache .ruff_cache docs/_build docs/gallery docs/reference/generated docs/sg_execution_times.rst
