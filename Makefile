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
	$(PY) -m pytest -q -n 2 --dist loadfile --durations=15 tests

# The quick loop: everything but the tests marked `slow` (under 3 minutes on 2 cores).
test-fast: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m "not slow" tests

# The API reference from the docstrings (pdoc), warnings as errors, into docs/api/.
docs: $(STAMP)
	rm -rf docs/api
	$(PY) tools/build_docs.py docs/api

bench: $(STAMP)
	@set -e; for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b; done

clean:
	rm -rf $(OUT) .pytest_cache
