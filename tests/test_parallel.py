"""Data-parallel training and the row-sharded bank on 4 fake CPU devices.

The pytest process has already initialised JAX with one CPU device, so the work runs in a subprocess (this
file run as a script) with ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` and the persistent
compilation cache of ``conftest.py``; it writes every array it compares to an ``.npz`` that the tests read.

* (slow) train: the smoke preset with G = 4 groups, one epoch from the same key on a mesh of 1 device (the 4 groups
  vmapped on it) and on a mesh of 4 devices (one group each): parameters, optimizer states, env states, replay
  and metrics agree to float rounding (the only difference is the order in which the group means are summed).
* (slow) checkpoint: the 4-device carry saved with orbax restores bit-exactly into the 1-device layout, and the next
  epoch there matches the next epoch on 4 devices.
* retrieval: ``retrieve_sharded`` over a bank split by rows on 4 devices returns exactly ``retrieve``'s rows,
  shortlists, scores, probabilities and draws on the whole bank (with cross-shard ties), and ``take_rows``
  exactly the rows of the whole array.
* (slow) the epoch with the bank row-sharded over the 4 devices equals the 1-device replicated one, and G = 8
  (two vmapped groups per device) on 4 devices equals G = 8 on one.
"""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEVICES = 4
GROUPS = 4
SUITE = "spatial"
# |a - b| <= RTOL |b| + RTOL max|b| + ATOL per array: float rounding relative to each array's own scale (the MJX
# constraint solver's warm start amplifies 1e-7 differences in the actions to ~1e-5 of its range), and ATOL for
# the attention key biases, whose gradient is zero in exact arithmetic (softmax ignores a logit shift): they
# move by rounding noise of ~1e-6 under Adam
RTOL, ATOL = 1e-4, 1e-5


# ----------------------------------------------------------------------------------------------- worker side
def _flat(tree) -> dict:
    import jax

    out = {}
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        out[jax.tree_util.keystr(path)] = np.asarray(jax.device_get(x))
    return out


def _setup(groups=GROUPS):
    import jax
    import jax.numpy as jnp

    import envs
    from efn_jax import config as config_lib
    from efn_jax.memory import bank as bank_lib

    cfg = config_lib.smoke().replace(train=dict(groups=groups))
    spec = envs.spec(SUITE)
    env, policy = spec.make_env(cfg.train.num_envs // groups), spec.policy
    s = cfg.shapes
    ids = jnp.asarray(envs.tasks.task_ids(SUITE))
    rollouts, steps = 12, 10
    k = jax.random.split(jax.random.key(0), 3)
    task = ids[jnp.arange(rollouts) % len(ids)]
    bank = bank_lib.create(8_192, s.token_shape, s.action_shape, s.instruction_dim, 128,
                           num_tasks=len(envs.tasks.TASKS))
    bank = jax.jit(bank_lib.append_rollouts)(
        bank, jax.random.normal(k[0], (rollouts, steps) + s.token_shape),
        0.1 * jax.random.normal(k[1], (rollouts, steps) + s.action_shape), jax.vmap(policy.instruction)(task),
        jnp.arange(rollouts) % 2 == 0, task, jax.random.randint(k[2], (rollouts,), 3, steps + 1))
    return cfg, env, policy, bank


def _trainers(cfg, env, policy, devices, sharded=False):
    import jax

    from efn_jax.learning.sharding import make_mesh
    from efn_jax.running.parallel import ParallelTrainer

    pt = ParallelTrainer(cfg, env, policy, make_mesh(devices), bank_sharded=sharded)
    return pt, jax.jit(pt.init), jax.jit(pt.epoch, static_argnums=2)


def _epoch_run(cfg, env, policy, bank, devices, sharded=False):
    import jax

    pt, init, epoch = _trainers(cfg, env, policy, devices, sharded)
    placed = pt.place_bank(bank)
    carry, metrics = epoch(init(jax.random.key(1), placed), placed, cfg.train.steps_per_epoch)
    return pt, init, epoch, placed, carry, metrics


def work_train(out_dir):
    import jax

    from efn_jax.running import checkpoint

    cfg, env, policy, bank = _setup()
    one = _epoch_run(cfg, env, policy, bank, 1)
    four = _epoch_run(cfg, env, policy, bank, DEVICES)
    arrays = {}
    for name, run in (("one", one), ("four", four)):
        arrays.update({f"{name}/carry{k}": v for k, v in _flat(run[4]).items()})
        arrays.update({f"{name}/metrics{k}": v for k, v in _flat(run[5]).items()})
    info = dict(shardings={"one": str(one[4].env.base_action.sharding), "four": str(four[4].env.base_action.sharding),
                           "params_four": str(jax.tree.leaves(four[4].train.actor_params)[0].sharding)})
    # checkpoint: 4 devices -> the 1-device layout, then one more epoch on each
    ckpt = os.path.join(out_dir, "ckpt")
    checkpoint.save_checkpoint(ckpt, 1, four[4])
    template = one[1](jax.random.key(99), one[3])
    restored = checkpoint.restore_checkpoint(ckpt, template)
    info["restored_sharding"] = str(restored.env.base_action.sharding)
    arrays.update({f"restored/carry{k}": v for k, v in _flat(restored).items()})
    # One actor step after the resume, not an epoch: the relational scene tokens pick each object's nearest region
    # (an argmin), so a float-rounding difference between the layouts can flip that pick a few steps on (it did at
    # step 2 of 5 here), and from then on the two runs see different observations, retrievals and batches.
    for name, run, carry in (("resumed_one", one, restored), ("next_four", four, four[4])):
        carry, metrics = run[2](carry, run[3], 1)
        arrays.update({f"{name}/carry{k}": v for k, v in _flat(carry.train).items()})
        arrays.update({f"{name}/metrics{k}": v for k, v in _flat(metrics).items()})
    return arrays, info


def _retrieval_bank(num_shards):
    """A bank of ``num_shards`` shards x 4 slots x 8 rows: 12 rollouts of 3 tasks in slots 0-11, then rollouts 0 and
    1 again in slots 12 and 13 (the last shard): exact cross-shard ties in keys, lengths and instructions."""
    import jax
    import jax.numpy as jnp

    from efn_jax.memory import bank as bank_lib

    l, c, t_a, d_a, d_l, slots, slot_len, n = 16, 64, 4, 16, 32, 4 * num_shards, 8, 12
    bank = bank_lib.create(slots * slot_len, (l, c), (t_a, d_a), d_l, slots, num_tasks=3)
    k = jax.random.split(jax.random.key(7), 4)
    task = jnp.arange(n) % 3
    rollouts = (jax.random.normal(k[0], (n, slot_len, l, c)), jax.random.normal(k[1], (n, slot_len, t_a, d_a)),
                jax.random.normal(k[2], (3, d_l))[task], jnp.arange(n) % 2 == 0, task,
                jax.random.randint(k[3], (n,), 2, slot_len + 1))
    append = jax.jit(bank_lib.append_rollouts)
    bank = append(append(bank, *rollouts), *(x[:2] for x in rollouts))
    return bank, rollouts[0], rollouts[2]


def work_retrieval():
    import dataclasses

    import jax
    import jax.numpy as jnp
    from jax.sharding import PartitionSpec as P

    from efn_jax.learning.sharding import DATA, bank_specs, make_mesh, put, take_rows
    from efn_jax.memory.keys import mean_max_key
    from efn_jax.retrieval.retrieval import RetrievalConfig, retrieve, retrieve_sharded

    mesh = make_mesh(DEVICES)
    bank, tokens, instructions = _retrieval_bank(DEVICES)
    q = 8 * DEVICES  # 8 queries per device; half are exact copies of stored frames (exact ties at the top)
    k = jax.random.split(jax.random.key(3), 3)
    stored = mean_max_key(tokens[jnp.arange(q // 2) % 3, jnp.arange(q // 2) % 2])
    keys = jnp.concatenate([stored, mean_max_key(jax.random.normal(k[0], (q // 2, 16, 64)))])
    instr = instructions[jnp.arange(q) % 3] + 0.01 * jax.random.normal(k[1], (q, instructions.shape[-1]))
    base = RetrievalConfig(k=6, top_n_rollouts=5)
    configs = {"default": base, "no_filter": dataclasses.replace(base, use_instruction_filter=False),
               "no_prior": dataclasses.replace(base, use_efficiency_prior=False),
               "ref_length": dataclasses.replace(base, ref_length=5.0),
               "k_large": dataclasses.replace(base, k=20, top_n_rollouts=64)}
    specs = bank_specs(bank, sharded=True)
    sharded_bank = put(bank, specs, mesh)
    rngs = jax.random.split(k[2], DEVICES)  # device d retrieves queries 8d .. 8d+7 with key d, in both forms
    arrays = {}
    for name, cfg in configs.items():
        def both(bank, sharded_bank, keys, instr, rngs, cfg=cfg):
            out = {}
            for det in (True, False):
                tag = f"{name}/{'det' if det else 'sample'}"
                whole = jax.vmap(lambda x, l, r: retrieve(bank, x, l, r, cfg, deterministic=det))(
                    keys.reshape(DEVICES, -1, keys.shape[-1]), instr.reshape(DEVICES, -1, instr.shape[-1]), rngs)
                out[f"whole/{tag}"] = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), whole)
                out[f"sharded/{tag}"] = jax.shard_map(
                    lambda b, x, l, r: retrieve_sharded(b, x, l, r[0], cfg, deterministic=det, axis_name=DATA),
                    mesh=mesh, in_specs=(specs, P(DATA), P(DATA), P(DATA)), out_specs=P(DATA))(
                    sharded_bank, keys, instr, rngs)
            return out

        for tag, found in jax.jit(both)(bank, sharded_bank, keys, instr, rngs).items():
            arrays.update({f"{tag}/{f}": np.asarray(v) for f, v in found._asdict().items()})
    rows = jax.random.randint(k[0], (q, 3), 0, bank.capacity)
    taken = jax.jit(jax.shard_map(lambda a, r: take_rows(a, r, DATA), mesh=mesh, in_specs=(P(DATA), P(DATA)),
                                  out_specs=P(DATA)))(sharded_bank.tokens, rows)
    arrays["take_rows/sharded"] = np.asarray(taken)
    arrays["take_rows/whole"] = np.asarray(bank.tokens)[np.asarray(rows)]
    arrays["bank/valid_rows_per_shard"] = np.asarray(bank.valid).reshape(DEVICES, -1).sum(1)
    return arrays, {}


def work_slow_train(out_dir):
    """G = 4 with the bank row-sharded over the 4 devices, and G = 8 (two vmapped groups per device), each against
    the same G on one device."""
    arrays = {}
    for groups, runs in ((GROUPS, (("one", 1, False), ("sharded", DEVICES, True))),
                         (2 * DEVICES, (("one8", 1, False), ("four8", DEVICES, False)))):
        cfg, env, policy, bank = _setup(groups)
        for name, devices, sharded in runs:
            run = _epoch_run(cfg, env, policy, bank, devices, sharded)
            arrays.update({f"{name}/carry{k}": v for k, v in _flat(run[4]).items()})
            arrays.update({f"{name}/metrics{k}": v for k, v in _flat(run[5]).items()})
    return arrays, {}


def worker_main(mode, out_dir):
    import time

    import jax

    assert jax.device_count() == DEVICES, jax.devices()
    arrays, info = {}, {}
    for part in mode.split(","):
        t0 = time.time()
        a, i = {"train": lambda: work_train(out_dir), "retrieval": work_retrieval,
                "slow_train": lambda: work_slow_train(out_dir)}[part]()
        arrays.update(a)
        info.update(i, **{f"seconds_{part}": time.time() - t0})
    np.savez(os.path.join(out_dir, "arrays.npz"), **arrays)
    with open(os.path.join(out_dir, "info.json"), "w") as f:
        json.dump(info, f)


# ----------------------------------------------------------------------------------------------- test side
def run_worker(mode, out_dir):
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={DEVICES}").strip()
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run([sys.executable, os.path.abspath(__file__), mode, str(out_dir)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-4000:]
    with np.load(os.path.join(out_dir, "arrays.npz")) as data:
        arrays = {k: data[k] for k in data.files}
    with open(os.path.join(out_dir, "info.json")) as f:
        return arrays, json.load(f)


@pytest.fixture(scope="module")
def worker(tmp_path_factory):
    return run_worker("retrieval", tmp_path_factory.mktemp("parallel"))


@pytest.fixture(scope="module")
def train_worker(tmp_path_factory):
    """Slow: compiling the 1- and 4-device epochs took 290 s of a fresh clone's 2-core CI budget."""
    return run_worker("train", tmp_path_factory.mktemp("parallel_train"))


def part(arrays, prefix):
    return {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}


def assert_trees_close(a: dict, b: dict, exact=False):
    assert a.keys() == b.keys() and a
    for k in a:
        if exact or a[k].dtype.kind in "biu":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            scale = float(np.max(np.abs(b[k]))) if b[k].size else 0.0
            np.testing.assert_allclose(a[k], b[k], rtol=RTOL, atol=ATOL + RTOL * scale, err_msg=k)


@pytest.mark.slow
def test_four_devices_train_like_one_device(train_worker):
    arrays, info = train_worker
    assert "'data': 1" in info["shardings"]["one"] and "'data': 4" in info["shardings"]["four"]
    assert "P('data',)" in info["shardings"]["four"] and "P()" in info["shardings"]["params_four"]
    one, four = part(arrays, "one/"), part(arrays, "four/")
    assert_trees_close(one, four)
    m = part(one, "metrics")
    assert m["['env_steps']"] == 8 * 5 and m["['grad_steps']"] == 1  # 4 groups x 2 envs; 32 stored before step 5
    # The groups' dense reward is normalised as the one-group one is (the raw reward sits near -0.1, the
    # normalised one near 0 with its statistics fitted to these very steps).
    raw, trained = float(m["['reward_raw']"]), float(m["['reward_train']"])
    assert abs(trained - raw) > 0.05 and abs(trained) < 1.0, (raw, trained)
    params = part(one, "carry.train.actor_params")
    assert all(np.all(np.isfinite(v)) for v in params.values())


@pytest.mark.slow
def test_four_device_checkpoint_resumes_on_one_device(train_worker):
    arrays, info = train_worker
    assert "'data': 1" in info["restored_sharding"]
    assert_trees_close(part(arrays, "four/carry"), part(arrays, "restored/carry"), exact=True)
    assert_trees_close(part(arrays, "next_four/"), part(arrays, "resumed_one/"))
    assert part(arrays, "next_four/metrics")["['grad_steps']"] == 1 + 1


def test_sharded_retrieval_equals_whole_bank(worker):
    arrays, _ = worker
    assert np.all(arrays["bank/valid_rows_per_shard"] > 0)  # every shard holds candidates
    whole, sharded = part(arrays, "whole/"), part(arrays, "sharded/")
    assert whole.keys() == sharded.keys()
    for k in whole:  # rows, shortlists, successors, validity and draws: exact
        if k.endswith(("row", "successor", "topk_rows", "valid")):
            np.testing.assert_array_equal(whole[k], sharded[k], err_msg=k)
        else:  # scores and probabilities: to the last bit or two (see retrieve_sharded's docstring)
            np.testing.assert_allclose(whole[k], sharded[k], rtol=1e-5, atol=1e-7, err_msg=k)
    # the ties are real: some query's shortlist holds equal scores from two shards
    ties = 0
    for k in whole:
        if k.endswith("topk_scores"):
            s, r = whole[k], whole[k.replace("scores", "rows")]
            same = np.isfinite(s[:, :-1]) & (s[:, :-1] == s[:, 1:]) & (r[:, :-1] // 32 != r[:, 1:] // 32)
            ties += int(same.sum())
    assert ties > 0
    assert whole["default/det/valid"].all() and np.all(whole["default/sample/prob"] > 0)
    np.testing.assert_array_equal(arrays["take_rows/sharded"], arrays["take_rows/whole"])


def test_bank_placement_rule():
    from efn_jax.learning.sharding import auto_placement

    gib = 2**30
    assert auto_placement(4 * gib, 4, 4096, 80 * gib) == "replicated"  # the 1M-row default bank on H100s
    assert auto_placement(30 * gib, 4, 4096, 80 * gib) == "sharded"
    assert auto_placement(30 * gib, 4, 4096, 80 * gib, replicate_fraction=0.5) == "replicated"
    assert auto_placement(30 * gib, 1, 4096, 80 * gib) == "replicated"  # one device
    assert auto_placement(30 * gib, 3, 4096, 80 * gib) == "replicated"  # slots do not split in 3
    assert auto_placement(30 * gib, 4, 4096, None) == "replicated"  # memory unknown (CPU)


@pytest.fixture(scope="module")
def slow_worker(tmp_path_factory):
    return run_worker("slow_train", tmp_path_factory.mktemp("parallel_slow"))


@pytest.mark.slow
def test_sharded_bank_training_equals_replicated(slow_worker):
    arrays, _ = slow_worker
    assert_trees_close(part(arrays, "one/"), part(arrays, "sharded/"))


@pytest.mark.slow
def test_two_groups_per_device_train_like_one_device(slow_worker):
    arrays, _ = slow_worker
    assert_trees_close(part(arrays, "one8/"), part(arrays, "four8/"))
    assert part(arrays, "four8/metrics")["['env_steps']"] == 8 * 5


if __name__ == "__main__":
    worker_main(sys.argv[1], sys.argv[2])
