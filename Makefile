# vsm-jax. `make train` and `make test` create the virtual environment when it is missing.
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: venv train test lint format collect evaluate plan damage view screenshots clean \
        bench-collect bench-train bench-query bench-eval bench-plan bench-damage bench-scaling \
        bench-e2e bench-torch bench-render bench-view

venv: $(STAMP)
$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	$(VPY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

# Every command is `vsm-jax <command>` (vsm_jax/cli/, also `python -m experiments.<command>`);
# `make train` writes runs/cpu.
VSM := $(VPY) -m vsm_jax.cli.main

train: venv
	$(VSM) train $(ARGS)

# The suite is mostly XLA compilation, which keeps one core busy: TEST_WORKERS processes share
# it out by file (module fixtures are built once); TEST_WORKERS=0 runs it in this process.
# TESTS picks files or node ids, e.g. `make test TESTS=tests/test_geometry.py`.
TEST_WORKERS ?= 2
TESTS ?= tests
test: venv
	$(VPY) -m pytest $(TESTS) -n $(TEST_WORKERS) --dist loadfile $(ARGS)

lint: venv
	$(VPY) -m ruff check vsm_jax experiments tests tools
	$(VPY) -m ruff format --check vsm_jax experiments tests tools

format: venv
	$(VPY) -m ruff format vsm_jax experiments tests tools
	$(VPY) -m ruff check --fix vsm_jax experiments tests tools

collect: venv
	$(VPY) -m experiments.collect $(ARGS)

evaluate: venv
	$(VSM) evaluate $(ARGS)

plan: venv
	$(VPY) -m experiments.plan $(ARGS)

damage: venv
	$(VPY) -m experiments.damage $(ARGS)

view: venv
	$(VSM) view $(ARGS)

# One PNG per viewer panel in docs/img/, through headless chromium (the browser test's code
# path), over a small dataset for the cameras panel (collected once, resumed after).
screenshots: venv
	$(VPY) -m experiments.collect --out runs/data-view --poses 40 --width 160 --height 120 \
		--shard-size 40 --no-progress
	$(VPY) -m experiments.view --data runs/data-view --screenshots docs/img $(ARGS)

# Benchmarks write JSON under bench/ (named by the machine they ran on).
bench-collect: venv
	$(VSM) bench collect $(ARGS)
bench-train: venv
	$(VSM) bench train $(ARGS)
bench-query: venv
	$(VSM) bench query $(ARGS)
bench-eval: venv
	$(VSM) bench eval $(ARGS)
bench-plan: venv
	$(VSM) bench plan $(ARGS)
bench-damage: venv
	$(VSM) bench damage $(ARGS)
bench-scaling: venv
	$(VSM) bench scaling $(ARGS)
bench-e2e: venv
	$(VSM) bench e2e $(ARGS)
bench-torch: venv
	$(VSM) bench torch $(ARGS)
bench-render: venv
	$(VSM) bench render $(ARGS)
bench-view: venv
	$(VSM) bench view $(ARGS)

clean:
	rm -rf runs .pytest_cache .ruff_cache
