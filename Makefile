# The README's two commands: `make run` (the main job) and `make test` (every test, lint, types).
# Both create or reuse .venv with nothing but python3 >= 3.11 on the machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
OUT ?= runs/quick
PRESET ?= quick

.PHONY: run test test-fast lint typecheck pytest bench docs clean

$(STAMP): pyproject.toml
	$(PY) -c 'import sys; assert sys.version_info >= (3, 11), "coadapt needs Python >= 3.11"'
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/coadapt reproduce --preset $(PRESET) --out $(OUT) --resume

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

typecheck: $(STAMP)
	$(BIN)/mypy

# Two pytest-xdist workers: most tests are one single-threaded compile, so the second core
# halves the wall time; tests that share a trained run share a worker (tests/conftest.py). A
# worker that dies (a Ray session going down can take its driver process along) is reported
# as its test's failure and replaced, so it cannot take the rest of the suite with it.
pytest: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup

test: lint typecheck pytest

# The inner loop, at most 90 s on 2 cores: the env, the trainer on a tiny config, the trigger,
# the config and the CLI's refusals. The tests marked slow (every test that trains a run end
# to end, tests/conftest.py, and the few single tests over a few seconds) are left to
# `make test`, which runs them all.
FAST := tests/env tests/adapt tests/learn tests/cli tests/experiment/test_config_checks.py \
	tests/experiment/test_config_departures.py tests/test_relations.py tests/test_numerics.py
test-fast: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadgroup -m "not slow and not ray" $(FAST)

# The documentation site, strictly (a broken link or a docstring mkdocstrings cannot read
# fails): build/site/index.html.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_env.py
	$(BIN)/python benchmarks/bench_trainer.py
	$(BIN)/python benchmarks/profile_episode.py
	$(BIN)/python benchmarks/bench_pipeline.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .mypy_cache build/site
