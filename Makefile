# raea: the two commands of the README.
#   make quickstart   install everything, then run the main job end to end on a small default
#   make test         install what the tests need, then lint, type-check and run the default test suite
# Both are idempotent: a finished install step is skipped.

VENV   ?= .venv
PY     := $(VENV)/bin/python
RAEA   := $(VENV)/bin/raea
PYTEST_ARGS ?= -m "not slow"

export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: install quickstart test lint slow-test install-maniskill test-maniskill

install:
	bash scripts/install.sh

quickstart: install
	bash scripts/quickstart.sh

lint: install
	$(VENV)/bin/ruff check src tests benchmarks
	$(VENV)/bin/ruff format --check src tests benchmarks
	$(VENV)/bin/mypy

# pytest exit 5 ("no tests collected") is an error here: a suite that runs nothing must not pass.
test: lint
	$(PY) -m pytest $(PYTEST_ARGS) -q

slow-test: install
	$(PY) -m pytest -m slow -q

# ManiSkill3 in its own environment (.venv-maniskill, numpy < 2 for its motion planner) with a private
# software Vulkan driver; its tests there (the main environment skips them)
install-maniskill: install
	bash scripts/install-maniskill.sh

test-maniskill: install-maniskill
	.venv-maniskill/bin/python -m pytest -q tests/sim/test_maniskill.py tests/sim/test_registry.py
