"""Float64 NumPy versions of the paper's equations, written independently of the library, for the tests."""
import numpy as np

from efn_jax import RewardConfig


def ref_normalize(x, eps=1e-6):
    return x / (np.linalg.norm(x, axis=-1, keepdims=True) + eps)


def ref_mean_max_key(f, eps=1e-6):
    t = ref_normalize(np.asarray(f, np.float64), eps)
    m = ref_normalize(t.mean(-2), eps)
    x = ref_normalize(t.max(-2), eps)
    return ref_normalize(0.5 * m + 0.5 * x, eps)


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
