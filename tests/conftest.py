"""Shared pytest setup: a persistent XLA compilation cache under .jax_cache (MJX programs take tens of
seconds to compile on CPU; reruns then load them from disk), and LLVM codegen at -O0 on CPU. The suite is
compile-bound: on a 2-core CPU (CI's size) the smoke training epoch compiles in 42 s at -O0 instead of 74 s,
and runs in 1.3 s instead of 0.4 s. Subprocesses (train.py, eval.py) inherit both settings, so they run, and
find in the cache, the programs the tests compiled."""
import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_ROOT, ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
