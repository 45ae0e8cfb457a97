# Two entry points: `make train` and `make test`. Both bootstrap .venv from pyproject.toml first
# (idempotent: a stamp file makes the second run skip pip when pyproject.toml has not changed). --no-compile: the
# bytecode of the ~9,600 installed modules is written when each is first imported instead (the suite imports a
# fraction of them): the install takes 46 s instead of 79 s on a 2-core CPU.
PYTHON ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-stamp
# pytest worker processes: the suite is compile-bound, one core each
JOBS ?= 2
export JAX_COMPILATION_CACHE_DIR ?= $(CURDIR)/.jax_cache

.PHONY: venv train test test-all clean

$(STAMP): pyproject.toml
	@test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --no-compile --disable-pip-version-check -e '.[dev]'
	@touch $(STAMP)

venv: $(STAMP)

train: venv
	$(VENV)/bin/python train.py --num_envs 256

# pytest exits 5 when it collected no test; that must fail, not pass. Whole test files go to one worker each
# (--dist loadfile), so a module's compiled fixtures are built once, in the order tests/conftest.py collects them
# (the longest first; --no-loadscope-reorder keeps it).
test: venv
	@$(VENV)/bin/python -m pytest -q -n $(JOBS) --dist loadfile --no-loadscope-reorder; rc=$$?; \
	  if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing" >&2; exit 1; fi; exit $$rc

# The long suite compiles at LLVM -O1 (tests/conftest.py keeps a level that is set): at -O0 XLA's CPU backend turns a
# ResAct gradient step of the smoke trainings into NaN parameters (the same program is finite at -O1 and by default).
test-all: venv
	XLA_FLAGS="--xla_backend_optimization_level=1 $$XLA_FLAGS" \
	  $(VENV)/bin/python -m pytest -q -n $(JOBS) --dist loadfile --no-loadscope-reorder -m "slow or not slow"

clean:
	rm -rf $(VENV) .jax_cache
