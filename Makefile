# The two commands a new user types (see README): `make run` and `make test`.
# Both set the machine up first (scripts/setup.sh), and only again when pyproject.toml changes.
VENV := .venv
STAMP := $(VENV)/.fgbench-installed

.PHONY: setup run test bench
setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

run: $(STAMP)
	$(VENV)/bin/fgbench run --all

test: $(STAMP)
	$(VENV)/bin/python -m pytest

bench: $(STAMP)
	$(VENV)/bin/python -m pytest benchmarks
