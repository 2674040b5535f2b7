# The two commands: `make demo` (the main job on an embedded default) and `make test`.
# Both bootstrap .venv/ first (idempotent; about a second when nothing changed).
PY := .venv/bin/python
DEMO_DIR ?= out/demo

.PHONY: bootstrap demo test lint bench clean

bootstrap:
	@bash tools/bootstrap.sh

demo: bootstrap
	@bash tools/demo.sh $(DEMO_DIR)

test: bootstrap
	@$(PY) -m pytest -q

lint: bootstrap
	@$(PY) -m ruff check pv_thermal_matcher test bench

clean:
	rm -rf .build out
