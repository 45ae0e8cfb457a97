"""Shared pytest setup: a persistent XLA compilation cache under .jax_cache (MJX programs take tens of
seconds to compile on CPU; reruns, and the second program of a test run that builds the same computation, load
them from disk), and two XLA CPU settings that trade run time for compile time. The suite is compile-bound: on a
2-core CPU the smoke training epoch compiles in 42 s at LLVM -O0 instead of 74 s, and runs in 1.3 s instead of
0.4 s; XLA's older loop emitters (``--xla_cpu_use_fusion_emitters=false``) compile the base policy's 25-decision
rollout in 14 s instead of 20 s and take the whole suite from 337 s to 291 s. Subprocesses (train.py, eval.py)
inherit these settings. One consequence for the tests: a function compiled into two programs (the env's tokens in
its step, and the same encoder jitted alone) agrees to float32 rounding, not bit for bit. A level set in XLA_FLAGS
is kept: ``make test-all`` sets -O1, since at -O0 the backend turns a gradient step of the multi-epoch smoke trainings
into NaN parameters (the ResAct run of test_baselines, the sites pipeline's; the same step is finite at -O1 and by
default, and at -O0 where the state it starts from is not also an output).

`make test` runs the files in two worker processes (pytest-xdist, whole files per worker); the files with the
longest compiles are collected first so that they start first."""
import os

import pytest

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_ROOT, ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
_FAST_COMPILE = ("--xla_backend_optimization_level=0", "--xla_cpu_use_fusion_emitters=false")
for _flag in _FAST_COMPILE:
    if _flag.split("=")[0] not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()


@pytest.fixture(scope="session")
def cfg():
    """The smoke preset: the small shapes and budgets of the CPU tests."""
    from efn_jax import config

    return config.smoke()


@pytest.fixture(scope="session")
def params(cfg):
    """Smoke-preset actor variables (a test module may define its own ``params``)."""
    import jax

    from efn_jax.learning import networks

    return networks.init_actor(cfg, jax.random.key(0))


@pytest.fixture(scope="module")
def append_info():
    """The bank's jitted single-rollout append (efn_jax.memory.bank.append_rollout_info)."""
    import jax

    from efn_jax.memory import bank

    return jax.jit(bank.append_rollout_info)


@pytest.fixture(scope="module")
def append_batch():
    """The bank's jitted batched append (efn_jax.memory.bank.append_rollouts_info)."""
    import jax

    from efn_jax.memory import bank

    return jax.jit(bank.append_rollouts_info)


LONGEST_FIRST = ("test_training.py", "test_eval.py", "test_envs.py", "test_sac.py", "test_learning.py",
                 "test_parallel.py", "test_retrieval.py", "test_bench.py", "test_baselines.py")


def pytest_collection_modifyitems(items):
    rank = lambda item: (LONGEST_FIRST.index(item.path.name) if item.path.name in LONGEST_FIRST
                         else len(LONGEST_FIRST))
    items.sort(key=rank)  # stable: the order inside a file is kept
