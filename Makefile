# Every target creates the virtual environment on first use (torch CPU build first, then the project).
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint bench soak clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

venv: $(STAMP)

# The main job: the closed-loop virtual testbed through the service (embedded SQLite).
demo: $(STAMP)
	$(BIN)/modnn demo --out out/demo

# Two workers, one test file per worker at a time (module fixtures stay in one process); most of the
# suite's time is real processes (serve, EnergyPlus, training children) that overlap well on two cores.
TEST_WORKERS ?= 2

test: $(STAMP)
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check service simulator_bridge gateway tests migrations

bench: $(STAMP)
	$(BIN)/python -m benchmarks.run --out benchmarks/results.json

# 10-minute soak: 20 gateways posting readings and asking for decisions every 0.5 s against a real
# modnn serve on loopback; server RSS and latency at the start and the end (docs/reliability.md).
soak: $(STAMP)
	$(BIN)/python -m benchmarks.soak --duration 600 --json out/soak.json

clean:
	rm -rf $(VENV) out .pytest_cache
