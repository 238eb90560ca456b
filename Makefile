# `make demo` and `make test` both create .venv and install the pinned dependencies first.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Python that writes bytecode caches even where PYTHONDONTWRITEBYTECODE is set (as on the
# development machine): without caches every process (pytest workers, env workers, Ray
# actors) compiled torch and ray again, ~5 s each, and the suite took ~75 s longer
PY := env -u PYTHONDONTWRITEBYTECODE $(BIN)/python
STAMP := $(VENV)/.installed

.PHONY: demo test lint bench clean

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# --no-compile: byte-compiling every installed module (torch, ray) took ~35 of the ~60 s;
	# $(PY) compiles what it imports on first use instead
	$(BIN)/pip install -q --no-compile -e '.[test]'
	$(BIN)/pip check
	# LeRobot's dataset loader for tests/test_lerobot.py: it pins torch<2.11, so it goes beside
	# the venv (--target, on sys.path only in that test) and `pip check` keeps passing
	rm -rf $(VENV)/lerobot
	$(BIN)/pip install -q --no-compile --no-deps --target $(VENV)/lerobot lerobot==0.4.4 datasets==4.8.5 \
		huggingface-hub==0.35.3 pandas==2.3.3 pytz==2026.6 dill==0.4.0 multiprocess==0.70.18 \
		xxhash==4.1.0 httpx==0.28.1 httpcore==1.0.9 h11==0.16.0 anyio==4.16.0
	touch $(STAMP)

demo: $(STAMP)
	$(PY) benchmarks/demo.py

test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	# one pytest worker per core (tests/conftest.py pins each to its core); slow tests first
	$(PY) -m pytest -q -n auto --dist worksteal

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks && $(BIN)/ruff format --check src tests benchmarks

clean:
	rm -rf runs/demo
