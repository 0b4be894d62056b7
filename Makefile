# The two commands of the README: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python

.PHONY: setup demo test lint clean

setup:
	bash scripts/setup.sh

demo: setup
	$(VENV)/bin/invrender run configs/demo.yaml --overwrite

test: setup
	$(PY) -m pytest -q tests

lint: setup
	$(VENV)/bin/ruff check invrender tests experiments scripts

clean:
	rm -rf runs/_tests .pytest_cache
