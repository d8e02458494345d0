# The two commands a new user types (see README): `make run` and `make test`.
# Both set the machine up first (scripts/setup.sh), and only again when pyproject.toml changes.
VENV := .venv
STAMP := $(VENV)/.fgbench-installed

.PHONY: setup run quick test bench
setup: $(STAMP)

$(STAMP): pyproject.toml scripts/setup.sh
	bash scripts/setup.sh

run: $(STAMP)
	$(VENV)/bin/fgbench run --all

# A first look (fgbench/profiles/quick.toml): two cells at the default profile's sizes.
quick: $(STAMP)
	$(VENV)/bin/fgbench run --all --profile quick

test: $(STAMP)
	$(VENV)/bin/python -m pytest

bench: $(STAMP)
	$(VENV)/bin/python -m pytest benchmarks
