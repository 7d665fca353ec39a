# The README's two commands: `make demo` and `make test`. Both bootstrap .venv from
# pyproject.toml and reinstall only when pyproject.toml is newer than the last install.
PY      := .venv/bin/python
STAMP   := .venv/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint typecheck pytest bench-smoke clean

$(STAMP): pyproject.toml
	@test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	.venv/bin/rtdom demo

lint: $(STAMP)
	.venv/bin/ruff check rtdom tests tools
	.venv/bin/ruff format --check rtdom tests tools

typecheck: $(STAMP)
	.venv/bin/mypy rtdom

pytest: $(STAMP)
	$(PY) -m pytest -q --durations=15

test: lint typecheck pytest

clean:
	rm -rf .venv .pytest_cache .mypy_cache .ruff_cache runs out
