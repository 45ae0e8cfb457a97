"""The retrieval layer: finding a bank step for a frame (Sec. 3.2, 3.4) and comparing frames (App. B.2).

``retrieval`` (the instruction filter, the efficiency prior, the top-k shortlist and the softmax over it),
``topk`` and ``tiles`` (its shortlist algorithms and their tile plans), ``kernels`` (the Pallas kernels) and
``similarity`` (Sinkhorn similarity). ``retrieve`` and ``Retrieved`` are importable from here. It imports only the
memory and base layers (``efn_jax.LAYERS``).
"""
from efn_jax.retrieval.retrieval import Retrieved, retrieve

__all__ = ["Retrieved", "retrieve"]
