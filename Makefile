# smctrack developer tasks.  Every target creates .venv on first use.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
VENV_STAMP := $(VENV)/.venv-stamp
# the package alone (its own dependencies: what `make reproduce` needs)
STAMP  := $(VENV)/.installed-stamp
# and the test extras (`make test`, `lint`, `typecheck`, `bench`: pytest, ruff, mypy, the
# optional backends the tests exercise)
TEST_STAMP := $(VENV)/.test-stamp
DOCS_STAMP := $(VENV)/.docs-stamp

.PHONY: reproduce test test-bounds test-newest lint typecheck bench docs clean

$(VENV_STAMP):
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	touch $(VENV_STAMP)

$(STAMP): pyproject.toml $(VENV_STAMP)
	$(BIN)/python -m pip install --quiet -e .
	touch $(STAMP)

$(TEST_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(TEST_STAMP)

## reproduce the paper's simulation study into out/reproduce (the package alone, no extras)
reproduce: $(STAMP)
	$(BIN)/smctrack reproduce --out out/reproduce --overwrite

## run the test suite
test: $(TEST_STAMP)
	$(BIN)/python -m pytest

## run the tests with numba's bounds checks compiled in (an index past an array's end raises
## IndexError instead of reading whatever memory follows), all but the `simd` ones (their vector
## code is what bounds checks change) and the `recompiles` ones (fast-math copies of the same
## sources, fresh-cache runs), with throw-away kernel caches: numba's cache index does not tell
## checked code from unchecked code.  The test files of BOUNDS_SKIP are left out: they check
## the command line, the output folders, the studies' files, figures and docs, and run the
## kernels only as the files kept here do (sweep, compare, simulate, the envs), not with other
## shapes (it keeps the CI run short); the identification, robustness, statistics and numba-wall
## tests likewise run the kernels through the same entry points
BOUNDS_SKIP := test_tune.py test_tune_outputs.py test_integrity.py test_outputs.py \
	test_sweep_integrity.py test_sweep_crash.py test_docs.py test_startup.py test_cli.py \
	test_cli_discovery.py test_figure_style.py test_figures.py test_report.py test_animate.py \
	test_exit_status.py test_overrides.py test_architecture.py test_tables.py test_types.py \
	test_identify.py test_robustness.py test_compare_draws.py test_stats.py test_numba_compat.py \
	test_tuned_assumptions.py test_transient_metrics.py
test-bounds: $(TEST_STAMP)
	@d=$$(mktemp -d) && trap 'rm -rf "$$d"' EXIT && \
	SMCTRACK_CACHE_DIR="$$d/smctrack" NUMBA_CACHE_DIR="$$d/numba" NUMBA_BOUNDSCHECK=1 \
	$(BIN)/python -m pytest -m "not simd and not recompiles" \
		$(foreach f,$(BOUNDS_SKIP),--ignore=tests/$(f))

## run the kernels' tests (NEWEST_TESTS) on the newest numba and llvmlite the package registry
## has, past the pin on numba in pyproject.toml: a throw-away venv that sees .venv's packages
## and holds the newest numba and llvmlite (and what they need, where .venv's is too old),
## with throw-away kernel caches.  A pass on a new numba release is the go-ahead to raise the
## pin and kernel/numba_compat.py's TESTED_NUMBA
NEWEST_TESTS := test_numba_compat.py test_jit.py test_jitcache.py test_soa.py test_simulate.py \
	test_fastmath.py::test_simulate_batch_takes_precision \
	test_fastmath.py::test_poly_functions_are_within_their_documented_accuracy
## (when the newest numba on the index is the one .venv has, `make test` ran these tests on it
## already: said, and skipped; NEWEST_FORCE=1 runs them anyway)
test-newest: $(TEST_STAMP)
	@newest=$$($(BIN)/python -m pip index versions numba 2>/dev/null | sed -n 's/^numba (\(.*\))$$/\1/p'); \
	have=$$($(BIN)/python -c 'import numba; print(numba.__version__)'); \
	if [ -z "$(NEWEST_FORCE)" ] && [ -n "$$newest" ] && [ "$$newest" = "$$have" ]; then \
		echo "test-newest: numba $$have is the newest on the package index; make test ran the kernels' tests on it"; \
		exit 0; \
	fi; \
	d=$$(mktemp -d) && trap 'rm -rf "$$d"' EXIT && \
	$(BIN)/python -m venv "$$d/venv" && \
	site='import sysconfig; print(sysconfig.get_path("purelib"))' && \
	$(BIN)/python -c "$$site" > "$$("$$d/venv/bin/python" -c "$$site")/smctrack-dev.pth" && \
	"$$d/venv/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade \
		numba llvmlite && \
	"$$d/venv/bin/python" -c 'import numba as n, llvmlite as l; print("numba", n.__version__, \
	"llvmlite", l.__version__)' && \
	PYTHONPATH=src SMCTRACK_CACHE_DIR="$$d/smctrack" NUMBA_CACHE_DIR="$$d/numba" \
	"$$d/venv/bin/python" -m pytest -x -p no:cacheprovider $(foreach f,$(NEWEST_TESTS),tests/$(f))

## ruff: lint and formatting (the same checks as .ci/run and .pre-commit-config.yaml)
lint: $(TEST_STAMP)
	$(BIN)/ruff check src tests benchmarks tools examples
	$(BIN)/ruff format --check src tests benchmarks tools examples

## type-check src/smctrack (mypy with the pydantic plugin, configured in pyproject.toml)
typecheck: $(TEST_STAMP)
	$(BIN)/mypy

bench: $(TEST_STAMP)
	$(BIN)/python benchmarks/bench.py

$(DOCS_STAMP): $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[docs]'
	touch $(DOCS_STAMP)

## build the documentation site (docs/*.md and the API reference from the docstrings) into site/
docs: $(DOCS_STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --site-dir site

clean:
	rm -rf out site .pytest_cache .mypy_cache
