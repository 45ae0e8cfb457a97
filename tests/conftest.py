"""Shared pytest setup: a persistent XLA compilation cache under .jax_cache (MJX programs take tens of
seconds to compile on CPU; reruns then load them from disk) and cheaper LLVM codegen on CPU (it cuts
the compile time of an MJX step by ~2.5x at no cost in run time here)."""
import os

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(_ROOT, ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
if "xla_llvm_disable_expensive_passes" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_llvm_disable_expensive_passes=true").strip()
