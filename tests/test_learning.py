"""A learning test that can fail: SAC on the dense Eq. 13 reward must teach the EFN residual a known correction.

The toy task. A point moves in the plane towards its task's goal (two tasks, goals at (+-0.35, 0), starts 0.6-0.9
from the goal). The frozen base policy's latent action encodes the step K * (goal - p) plus a fixed systematic
offset b (|b| = 0.1), so the base converges to goal + b / K, 0.33 from the goal and outside the success radius
(0.15): it succeeds only from the starts whose straight path to that point crosses the goal disc (15-23%). The
frozen tokens are random Fourier features of the position, so the Sinkhorn similarity of two frames falls smoothly
with the distance between their points (0.98 at 0.1, 0.93 at 0.2, 0.72 at 0.5) and the mean-max keys retrieve
nearby steps. The offline bank holds the successful rollouts of an oracle, the base policy with the offset
removed, 64 per task. The instruction filter (one-hot task embeddings) keeps the task's own rollouts: where the
two tasks' starts overlap, the other task's steps lead to the other goal.

Why it tests learning. The only training signal is Eq. 13: the next frame's similarity to the successor of the
retrieved step, i.e. to where the oracle went from a nearby point. The residual that maximises it cancels the
offset, so the correction to learn is known: -b. There is no success bonus, so the env's success never enters the
return, and gamma is 0: the critic regresses the immediate Eq. 13 reward of the executed action, so a reward
computed from the wrong frames cannot be made up for by bootstrapping from a later frame (with the paper's
gamma 0.98 a reward that reads F_t instead of F_{t+1} still teaches the correction one step late) and learning
converges within the small CPU budget on every seed tried. The test trains with the library's loop
(``Trainer``, ``experiment.jit_epoch``: retrieval, Eq. 13, the running reward normaliser, replay, the SAC losses
and optimisers), then evaluates the frozen deterministic EFN (``controllers.efn``) and the frozen base policy on the
same 256 reset keys (``collect.run_episodes``). It asserts that EFN beats the base by more than both 95% Wilson
half-widths and reaches most of the oracle's 100% success, and that its mean decoded correction points along -b
(cosine > 0.5) with about its length. Each of these failed when the signal was broken on purpose: Eq. 13 weights
all zero, the reward negated, s_next taken against the retrieved step instead of its successor, s_next and s_stay
read from F_t instead of F_{t+1}, the residual scale near zero, a training env that ignores the residual, a frozen
critic or actor, an actor that minimises Q, the reward dropped from the critic target, no instruction filter.
Seeds 0-9 of this configuration all pass (EFN 85-100% against the base's 15-23%); ``SEED`` fixes one.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import State

from efn_jax import config as config_lib
from efn_jax.config import Shapes
from efn_jax.learning import controllers
from efn_jax.memory import bank as bank_lib
from efn_jax.memory.collect import append_episodes, run_episodes
from efn_jax.metrics import gap_outside_intervals, summarize
from efn_jax.running import experiment
from efn_jax.running.trainer import Trainer

GOALS = np.array([[-0.35, 0.0], [0.35, 0.0]], np.float32)  # one goal per task
START_RADII = (0.6, 0.9)  # episodes start uniformly on this annulus around the goal
K = 0.3  # the base (and oracle) step is K * (goal - position)
OFFSET = 0.1 * np.array([0.6, -0.8], np.float32)  # the base policy's systematic error b, in control units
SUCCESS_RADIUS = 0.15
HORIZON = 12
MAX_STEP = 0.5  # the env clips each control to +-MAX_STEP
LATENT_GAIN = 0.5  # decode: control = LATENT_GAIN * mean over the action tokens
ROLLOUTS_PER_TASK = 64  # oracle rollouts per task in the bank
EVAL_EPISODES = 256
SEED = 0

SHAPES = Shapes(num_tokens=4, token_dim=32, action_tokens=2, action_dim=2, instruction_dim=len(GOALS))
_features = np.random.default_rng(1234)
_SCALES = np.array([0.3, 0.4, 0.5, 0.6], np.float32)  # one length scale per token
_FREQ = (_features.standard_normal((SHAPES.num_tokens, SHAPES.token_dim, 2)) / _SCALES[:, None, None]).astype(
    np.float32)
_PHASE = _features.uniform(0.0, 2.0 * np.pi, (SHAPES.num_tokens, SHAPES.token_dim)).astype(np.float32)

# The smoke preset with tiny networks, the fast preset's SAC step sizes (lr 1e-3, tau 0.02, alpha 0.01) and
# gamma 0 (see the module docstring), 4 gradient steps of batch 64 per actor step, 12 epochs of 25 actor steps on
# 32 envs: 9,600 env steps and 1,200 gradient steps.
CONFIG = config_lib.get_preset("smoke").replace(
    shapes=SHAPES,
    network=dict(width=16, num_heads=1, head_hidden=16, encoder_layers=0, actor_latents=2),
    retrieval=dict(top_n_rollouts=ROLLOUTS_PER_TASK),  # the instruction filter keeps exactly the task's rollouts
    sac=dict(gamma=0.0, batch_size=64, updates_per_step=4, actor_lr=1e-3, critic_lr=1e-3, init_alpha=0.01,
             tau=0.02, replay_capacity=8192),
    train=dict(num_envs=32, steps_per_epoch=25, total_steps=32 * 25 * 12, seed=SEED))


def encode(position):
    """The frozen tokens [..., L, C] of a position [..., 2]: random Fourier features, one length scale per token."""
    phase = jnp.einsum("lcd,...d->...lc", _FREQ, position) + _PHASE
    return jnp.sqrt(2.0 / SHAPES.token_dim) * jnp.cos(phase)


class PointEnv:
    """Batched, auto-resetting point-mass env (brax ``State``; ``pipeline_state`` is the position [E, 2]). Env i
    always runs task i % 2. On the step that ends an episode the state is already the next episode's first one, and
    ``info['last_success']`` / ``info['last_steps']`` hold the finished episode's outcome."""

    def __init__(self, num_envs: int):
        self.num_envs = num_envs
        self.task_id = jnp.arange(num_envs, dtype=jnp.int32) % len(GOALS)

    def _start(self, keys):
        def one(key, goal):
            angle_key, radius_key = jax.random.split(key)
            angle = jax.random.uniform(angle_key, (), minval=0.0, maxval=2.0 * np.pi)
            radius = jax.random.uniform(radius_key, (), minval=START_RADII[0], maxval=START_RADII[1])
            return goal + radius * jnp.stack([jnp.cos(angle), jnp.sin(angle)])

        return jax.vmap(one)(keys, jnp.asarray(GOALS)[self.task_id])

    @staticmethod
    def _split(keys):
        keys = jax.vmap(jax.random.split)(keys)
        return keys[:, 0], keys[:, 1]

    def reset(self, rng) -> State:
        chain, episode = self._split(jax.random.split(rng, self.num_envs))
        position = self._start(episode)
        zero = jnp.zeros(self.num_envs, jnp.float32)
        info = dict(task_id=self.task_id, steps=jnp.zeros(self.num_envs, jnp.int32), rng=chain,
                    last_success=zero, last_steps=jnp.zeros(self.num_envs, jnp.int32))
        return State(position, encode(position), zero, zero, dict(subgoals=zero), info)

    def step(self, state: State, control) -> State:
        position = state.pipeline_state + jnp.clip(control, -MAX_STEP, MAX_STEP)
        steps = state.info["steps"] + 1
        success = jnp.linalg.norm(position - jnp.asarray(GOALS)[self.task_id], axis=-1) < SUCCESS_RADIUS
        done = success | (steps >= HORIZON)
        chain, episode = self._split(state.info["rng"])
        position = jnp.where(done[:, None], self._start(episode), position)
        info = dict(task_id=self.task_id, steps=jnp.where(done, 0, steps), rng=chain,
                    last_success=jnp.where(done, success, state.info["last_success"]).astype(jnp.float32),
                    last_steps=jnp.where(done, steps, state.info["last_steps"]))
        success = success.astype(jnp.float32)
        return State(position, encode(position), success, done.astype(jnp.float32), dict(subgoals=success), info)


class PointPolicy:
    """The frozen base policy: its latent action encodes K * (goal - p) + OFFSET on every action token."""

    shapes = SHAPES

    def tokens(self, state):
        return state.obs

    def instruction(self, task_id):
        return jax.nn.one_hot(task_id, SHAPES.instruction_dim)

    def latent_action(self, state, rng):
        step = K * (jnp.asarray(GOALS)[state.info["task_id"]] - state.pipeline_state) + OFFSET
        return jnp.broadcast_to(step / LATENT_GAIN, SHAPES.action_shape)

    def decode(self, latent):
        return LATENT_GAIN * jnp.mean(latent, axis=-2)


POLICY = PointPolicy()


def oracle(env_state, base_latent, memory, rng):
    """A controller that removes the offset from the base action: the demonstrations the bank holds."""
    return base_latent - OFFSET / LATENT_GAIN, memory, None


@jax.jit
def build_bank(rng):
    """(bank of the oracle's rollouts, ROLLOUTS_PER_TASK per task; the oracle's success rate)."""
    n = ROLLOUTS_PER_TASK * len(GOALS)
    episodes = run_episodes(PointEnv(n), POLICY, oracle, None, n, HORIZON, rng, record=True)
    bank = bank_lib.create(n * HORIZON, SHAPES.token_shape, SHAPES.action_shape, SHAPES.instruction_dim, n,
                           num_tasks=len(GOALS))
    return append_episodes(bank, episodes, POLICY, admit=episodes.success), jnp.mean(episodes.success)


def train(config, bank, seed, env=None, policy=POLICY):
    """The actor parameters after ``config.train.total_steps`` env steps of the library's training loop on ``env``
    (default: a ``PointEnv`` of ``config.train.num_envs`` envs) with the frozen ``policy``; with ``bank.grow`` the
    bank (which must have free slots) grows with the policy's successes between epochs, as in
    ``experiment.train``."""
    t = config.train
    trainer = Trainer(config, env or PointEnv(t.num_envs), policy, horizon=HORIZON)
    carry = jax.jit(trainer.init)(jax.random.key(seed), bank)
    epoch = experiment.jit_epoch(trainer)
    first = int(bank.num_inserted)
    grow = jax.jit(lambda b, c: trainer.grow_bank(b, c, first)) if config.bank.grow else None
    for _ in range(t.total_steps // (t.num_envs * t.steps_per_epoch)):
        carry, metrics = epoch(carry, bank, t.steps_per_epoch)
        if grow is not None:
            bank, carry, _ = grow(bank, carry)
    return carry.train.actor_params, {k: float(v) for k, v in metrics.items()}


def evaluate(config, params, bank, seed):
    """The frozen EFN and the frozen base policy on the same EVAL_EPISODES reset keys (one compiled rollout for
    both), and EFN's mean correction decode(a_t) - decode(a0_t) over the decisions of its episodes."""
    memory = (None, None)  # the base policy's and EFN's carries: neither keeps one

    @jax.jit
    def rollout(params, bank, rng, index):
        control = controllers.switch([controllers.base(), controllers.efn(POLICY, config, params, bank)], index)
        episodes = run_episodes(PointEnv(EVAL_EPISODES), POLICY, control, memory, EVAL_EPISODES, HORIZON, rng)
        executed, base = episodes.info.executed, jnp.swapaxes(episodes.base_actions, 0, 1)  # [T, E, T_a, D_a]
        correction = jax.vmap(jax.vmap(POLICY.decode))(executed) - jax.vmap(jax.vmap(POLICY.decode))(base)
        taken = (jnp.arange(HORIZON)[:, None] < episodes.steps[None]).astype(jnp.float32)[..., None]
        return episodes.success, episodes.steps, episodes.finished, jnp.sum(correction * taken, (0, 1)) / jnp.sum(taken)

    rng = jax.random.key(seed + 1)
    results = {}
    for name, index in (("efn", 1), ("base", 0)):
        success, steps, finished, correction = rollout(params, bank, rng, jnp.int32(index))
        results[name] = summarize(success, steps, finished)
        results[f"{name}_correction"] = np.asarray(correction)
    return results


def run(config=CONFIG, seed=SEED) -> dict:
    """Bank, training and evaluation; returns the evaluation with the oracle's success and the last epoch's
    training metrics."""
    bank, oracle_success = build_bank(jax.random.key(seed + 2))
    params, metrics = train(config, bank, seed)
    results = evaluate(config, params, bank, seed)
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(params))
    return dict(results, oracle_success=float(oracle_success), metrics=metrics, finite=finite)


@pytest.mark.slow  # ~45 s of training on 2 cores
def test_efn_learns_to_cancel_the_base_policy_offset():
    r = run()
    assert r["oracle_success"] == 1.0  # the bank holds only successful demonstrations
    assert r["finite"], f"training produced non-finite actor parameters (metrics {r['metrics']})"
    efn, base = r["efn"], r["base"]
    summary = (f"EFN {efn['success']:.1f}% [{efn['ci_low']:.1f}, {efn['ci_high']:.1f}] vs base "
               f"{base['success']:.1f}% [{base['ci_low']:.1f}, {base['ci_high']:.1f}]")
    assert gap_outside_intervals(efn, base), summary
    assert efn["success"] >= 75.0, f"EFN stays far from the oracle's 100%: {summary}"
    correction, target = r["efn_correction"], -OFFSET
    cosine = float(correction @ target / (np.linalg.norm(correction) * np.linalg.norm(target) + 1e-12))
    along = float(correction @ target / np.linalg.norm(target) ** 2)  # the correction's length along -b, in |b|
    assert cosine > 0.5, f"mean correction {correction} does not point along -offset {target} (cosine {cosine:.2f})"
    assert 0.5 < along < 1.5, f"mean correction {correction} is {along:.2f} x the offset to cancel {target}"
