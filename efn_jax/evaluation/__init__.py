"""The evaluation layer: frozen evaluation with live bank growth (Sec. 3.4, Sec. 4, App. B.4).

``evaluator`` (one compiled rollout for every method and its wave loop), ``pipeline`` (a whole evaluation:
``evaluate`` and its ``EvalSettings``, both importable from here), ``dependence`` (does a policy read its
experience?), ``report`` (Table 1) and ``plots``.
"""
_PIPELINE = ("EvalSettings", "evaluate")

__all__ = list(_PIPELINE)


def __getattr__(name):
    if name in _PIPELINE:
        from efn_jax.evaluation import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'efn_jax.evaluation' has no attribute {name!r}")
