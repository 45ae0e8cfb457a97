"""Float64 NumPy versions of the paper's equations, written independently of the library, for the tests."""
import jax
import numpy as np

from efn_jax import RewardConfig


def ref_normalize(x, eps=1e-6):
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + eps)


def ref_mean_max_key(f, eps=1e-6):
    t = ref_normalize(np.asarray(f, np.float64), eps)
    m = ref_normalize(t.mean(-2), eps)
    x = ref_normalize(t.max(-2), eps)
    return ref_normalize(0.5 * m + 0.5 * x, eps)


def ref_entity_key(f, eps=1e-6):
    t = ref_normalize(np.asarray(f, np.float64), eps)
    return ref_normalize(t.reshape(t.shape[:-2] + (-1,)), eps)


def ref_logsumexp(a, axis):
    m = a.max(axis=axis, keepdims=True)
    return (m + np.log(np.exp(a - m).sum(axis=axis, keepdims=True))).squeeze(axis)


def ref_sinkhorn(x, y, eps_ot=0.05, n_iter=50):
    """Plain float64 log-domain Sinkhorn, written independently of the library."""
    s = ref_normalize(np.asarray(x, np.float64)) @ ref_normalize(np.asarray(y, np.float64)).T
    logk = s / eps_ot
    n1, n2 = s.shape
    f = np.zeros(n1)
    g = np.zeros(n2)
    for _ in range(n_iter):
        f = -np.log(n1) - ref_logsumexp(logk + g[None, :], 1)
        g = -np.log(n2) - ref_logsumexp(logk + f[:, None], 0)
    plan = np.exp(f[:, None] + logk + g[None, :])
    score = (plan * s).sum()
    return plan, 0.5 * (np.clip(score, -1, 1) + 1)


def ref_reward(s_next, s_cur, s_stay, c=RewardConfig()):
    p = s_next - s_cur
    n = max(c.eps - p, 0.0)
    r = c.w_abs * s_next + c.w_prog * max(p, 0.0) + c.w_mot * (1 - s_stay) - c.w_lazy * s_next * n * s_stay - c.lam_time
    return float(np.clip(r, -1, 1))


def _ref_layer_norm(x, p, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def _ref_gelu(x):  # the tanh approximation (flax's default)
    return 0.5 * x * (1 + np.tanh(np.sqrt(2 / np.pi) * (x + 0.044715 * x ** 3)))


def _ref_dense(x, p):
    return x @ p["kernel"] + p["bias"]


def _ref_attention(x, p):
    q, k, v = (np.einsum("tc,chd->thd", x, p[n]["kernel"]) + p[n]["bias"] for n in ("query", "key", "value"))
    logits = np.einsum("qhd,khd->hqk", q, k) / np.sqrt(q.shape[-1])
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    out = np.einsum("hqk,khd->qhd", w, v)
    return np.einsum("qhd,hdc->qc", out, p["out"]["kernel"]) + p["out"]["bias"]


def ref_bc_forward(params, entities, instruction, slots, num_tokens=16):
    """The BC base policy's transformer (envs/bc_policy.py) in float64: entity rows [E, F] placed at ``slots``, the
    instruction at token ``num_tokens - 1``, learned kind embeddings added, pre-LN blocks, a final LayerNorm ->
    (tokens [num_tokens, C], layer-normalised latent action tokens, decoded control chunk)."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params["params"])
    width = p["embed"]["kernel"].shape[1]
    x = np.zeros((p["kind"].shape[0], width))
    x[list(slots)] = _ref_dense(np.asarray(entities, np.float64), p["embed"])
    x[num_tokens - 1] = _ref_dense(np.asarray(instruction, np.float64), p["embed_instruction"])
    x = x + p["kind"]
    for i in range(sum(k.startswith("blocks_") for k in p)):
        b = p[f"blocks_{i}"]
        x = x + _ref_attention(_ref_layer_norm(x, b["LayerNorm_0"]), b["MultiHeadDotProductAttention_0"])
        h = _ref_layer_norm(x, b["LayerNorm_1"])
        x = x + _ref_dense(_ref_gelu(_ref_dense(h, b["Dense_1"])), b["Dense_0"])
    x = _ref_layer_norm(x, p["out_norm"])
    z = _ref_dense(x[num_tokens:], p["latent_head"])
    z = (z - z.mean(-1, keepdims=True)) / np.sqrt(z.var(-1, keepdims=True) + 1e-6)
    control = np.tanh(_ref_dense(_ref_gelu(_ref_dense(z, p["decoder"]["Dense_0"])), p["decoder"]["Dense_1"]))
    return x[:num_tokens], z, control
