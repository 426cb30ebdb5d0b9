# The two entry points of the README: `make demo` (the main job) and `make test` (everything CI checks).
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: bootstrap demo test lint typecheck pytest firmware clean

bootstrap:
	./scripts/bootstrap.sh

demo: bootstrap
	$(VENV)/bin/polo demo

lint: bootstrap
	$(VENV)/bin/ruff check host sdr calibration hw firmware tests

typecheck: bootstrap
	$(VENV)/bin/mypy host sdr calibration hw firmware

pytest: bootstrap
	$(PY) -m pytest -q

test: lint typecheck pytest

firmware: bootstrap
	$(PY) -m polo.firmware.build

clean:
	rm -rf $(VENV) build dist *.egg-info .pytest_cache .mypy_cache .ruff_cache
