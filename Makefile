# Two entry points: `make demo` (the main job) and `make test`. Both set everything up first.
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: setup test demo demo-driving demo-carracing bench lint format

$(VENV)/.installed: pyproject.toml scripts/bootstrap.sh
	VENV=$(VENV) bash scripts/bootstrap.sh
	touch $@

setup: $(VENV)/.installed

lint: setup
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest -n 2 --dist loadfile

demo: setup
	$(BIN)/d2bc reproduce claw --preset quick --out outputs/claw-quick

# The quick CARLA route-free experiment (Table 6, Figs. 3-6) and the quick CarRacing one (Table S1).
demo-driving: setup
	$(BIN)/d2bc reproduce carla-free --preset quick --out outputs/carla-free-quick

demo-carracing: setup
	$(BIN)/d2bc reproduce carracing --preset quick --out outputs/carracing-quick

bench: setup
	$(BIN)/python benchmarks/bench_inference.py --json
	$(BIN)/python benchmarks/bench_train.py --json

format: setup
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .
