# The two commands a new user needs: `make demo` and `make test`.
# Both create .venv if missing, install the pinned packages and MuJoCo's rendering libraries.
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: demo test setup system-deps benchmarks

$(STAMP): pyproject.toml requirements.lock
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c requirements.lock -e '.[dev]'
	touch $(STAMP)

system-deps:
	bash scripts/install_system_deps.sh

setup: $(STAMP) system-deps

demo: setup
	$(VENV)/bin/vismpc demo --out runs/demo

test: setup
	$(VENV)/bin/ruff check src tests benchmarks scripts
	$(PY) -m pytest -q -n 2 --dist loadfile tests

benchmarks: setup
	$(PY) benchmarks/speed/env_throughput.py
	$(PY) benchmarks/speed/train_speed.py
