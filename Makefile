# One-command entry points; each target sets up .venv itself on a fresh machine.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test test-fast docs bench setup clean

$(STAMP): requirements.txt requirements-nodeps.txt pyproject.toml tools/setup_env.sh
	VENV=$(VENV) bash tools/setup_env.sh

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/dinloc demo --out $(OUT)

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q tests

# The quick loop: everything but the tests marked `slow` (under 3 minutes on 2 cores).
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m "not slow" tests

# The API reference from the docstrings (pdoc), warnings as errors, into docs/api/.
DOC_MODULES := dinloc_jax dinloc_jax.geometry dinloc_jax.features dinloc_jax.masks dinloc_jax.scoring \
	dinloc_jax.rendering dinloc_jax.localization dinloc_jax.evaluation dinloc_jax.data dinloc_jax.plugins \
	dinloc_jax.distributed dinloc_jax.cli
docs: $(STAMP)
	rm -rf docs/api
	$(PY) -W error::UserWarning -m pdoc --docformat markdown -o docs/api $(DOC_MODULES)
	@echo "API reference in docs/api/index.html"

bench: $(STAMP)
	@set -e; for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b; done

clean:
	rm -rf $(OUT) .pytest_cache
