"""The memory layer: the experience bank and how experience enters it.

``keys`` (the mean-max key, Eq. 1-2), ``bank`` (the fixed-capacity bank, a pytree), ``bank_io`` (saving and
loading it), ``bank_format`` (its layout on disk and the checks of a saved bank), ``collect`` (batched episodes
and their append), ``demos`` (site demonstrations) and ``growth`` (the evaluation bank and live growth under the
per-task cap). It imports only the base layer (``efn_jax.LAYERS``).
"""
