"""A whole frozen evaluation (``eval.py``): the protocol (``EvalSettings``), the bank each suite starts from, the
volume curve, the baselines' checkpoints, one suite's rows, figures and results.json, and the suites in parallel
workers. The compiled rollout and its wave loop are ``efn_jax.evaluation.evaluator``'s (``Evaluator``).

The module never imports ``envs``: ``make_spec(suite, tasks)`` gives each suite's ``EnvSpec``.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from efn_jax import config as config_lib
from efn_jax.config import EFNConfig
from efn_jax.errors import UsageError
from efn_jax.evaluation import report
from efn_jax.evaluation.evaluator import (BASE, BASELINES, GROWS, KNN_RAG, MAIN, METHODS, Baseline, Evaluator,
                                          planned_waves, retrieval_quality)
from efn_jax.evaluation.live_growth import DEFAULT_SIMILARITY_THRESHOLD, DETECTORS
from efn_jax.learning.reward import reward_along_rollout
from efn_jax.learning.sharding import device_name
from efn_jax.memory import bank as bank_lib
from efn_jax.memory import demos, growth
from efn_jax.memory.bank import RETENTIONS, ExperienceBank
from efn_jax.memory.growth import ADMIT
from efn_jax.memory.keys import mean_max_key
from efn_jax.memory.plan import plan_bank
from efn_jax.retrieval.retrieval import retrieve
from efn_jax.running import footprint, offline, runs

# ----------------------------------------------------------------------------------------------- a whole evaluation
CHOICES = dict(admit=ADMIT, retention=RETENTIONS, success_detector=DETECTORS)  # the EvalSettings fields with choices


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """The protocol of one evaluation (``eval.py``'s flags): which methods and caps, how many episodes, how the
    bank grows."""

    methods: tuple[str, ...] = METHODS  # a subset of METHODS (put in the paper's order)
    vol: tuple[int, ...] = (300, 1000)  # per-task caps in rollouts, one EFN row each (kNN-RAG grows under the largest)
    episodes_per_task: int = 150
    wave_envs: int = 512
    min_waves: int = 1
    warmup_waves: int = 0  # growth methods: unscored waves that only grow the bank first
    admit: str = "success"  # which finished rollouts growth appends: "success" or "all"
    retention: str = "shortest_success"  # which rollout a task at its cap replaces
    success_detector: str = "env"  # "env" or "similarity" (App. C.1's final-frame detector)
    similarity_threshold: float = DEFAULT_SIMILARITY_THRESHOLD
    retrieval_temperature: float = 0.0  # EFN: 0 = argmax retrieval; > 0 samples softmax(score / T)
    seed: int = 0
    plots: bool = True
    # The deployment's experience when it starts: at most this many offline rollouts per task and site (-1: the
    # whole offline bank); growth then adds its own.
    start_rollouts: int = -1
    # Collect the offline bank at the evaluated env with the base policy (``eval_bank``) instead of using the one
    # the policy was exported with: a deployment at sites the policy never trained on brings no experience of them.
    fresh_bank: bool = False
    # The volume curve (Fig. "threeplots"): EFN and kNN-RAG frozen, without growth, from a bank of the first V offline
    # rollouts of each task and site, for each V here
    volume_curve: tuple[int, ...] = ()
    # eval.py --site_demos N: the deployment starts from N site demonstrations per task at every evaluated site
    # (``efn_jax.memory.demos``: the spec's demonstrator, collected at the evaluated envs from the evaluation seed)
    # instead of base rollouts, and the volume curve counts demonstrations; N is the demonstrations per task at the
    # most-demonstrated site, as in train.py. None: off
    site_demos: int | None = None

    def __post_init__(self):
        for name, valid in CHOICES.items():
            if getattr(self, name) not in valid:
                raise UsageError(f"{name} must be one of {', '.join(valid)}, got {getattr(self, name)!r}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad or not self.methods:
            raise UsageError(f"unknown method(s) {', '.join(bad) or '(none given)'}; valid: {', '.join(METHODS)}")
        object.__setattr__(self, "methods", tuple(m for m in METHODS if m in self.methods))
        object.__setattr__(self, "vol", tuple(sorted(set(self.vol))))
        if not self.vol or self.vol[0] < 1:
            raise UsageError(f"vol must be positive integers, got {self.vol}")
        for name, ok, want in (  # NaN fails every comparison, so each rule refuses it
                *((n, lambda v: v > 0, "positive") for n in ("episodes_per_task", "wave_envs", "min_waves")),
                ("warmup_waves", lambda v: v >= 0, ">= 0"),
                ("seed", lambda v: 0 <= v < 2**31, "in [0, 2147483648) (JAX keeps a seed's low 32 bits)"),
                ("retrieval_temperature", lambda v: 0 <= v < math.inf, "finite and >= 0"),
                ("similarity_threshold", lambda v: 0 <= v <= 1, "in [0, 1] (a Sinkhorn similarity)"),
                ("start_rollouts", lambda v: v >= -1, ">= 0 (or -1: the whole offline bank)"),
                ("site_demos", lambda v: v is None or v >= 0, ">= 0 (or None: no demonstrations)")):
            if not ok(getattr(self, name)):
                raise UsageError(f"{name} must be {want}, got {getattr(self, name)}")
        if self.site_demos is not None and self.start_rollouts >= 0:
            raise UsageError("site_demos and start_rollouts both set the starting bank; give one")
        object.__setattr__(self, "volume_curve", tuple(sorted(set(int(v) for v in self.volume_curve))))
        if self.volume_curve and self.volume_curve[0] < 0:
            raise UsageError(f"volume_curve takes rollout counts >= 0, got {self.volume_curve}")

    def record(self) -> dict:
        """The settings as results.json records them (the threshold only where the detector reads it)."""
        d = dataclasses.asdict(self)
        d.update(vol=list(self.vol), methods=list(self.methods), volume_curve=list(self.volume_curve))
        if self.success_detector != "similarity":
            d["similarity_threshold"] = None
        del d["plots"]
        return d


FRESH_BANK_STREAM = 40_000  # the seed offset of a bank collected at evaluation (``eval_bank``)


def eval_bank(spec, main, settings: EvalSettings) -> ExperienceBank:
    """The offline bank an evaluation starts from (``start_per_task`` of it per task and site): the one exported
    with the policy ``main`` (a ``LoadedPolicy``); with ``settings.site_demos`` the spec's site demonstrations,
    as many per task and site as the start and the volume curve need, from the evaluation seed; or, with
    ``settings.fresh_bank``, the base policy's rollouts on ``spec`` collected as training collects its own
    (``offline.offline_bank``: the policy's bank settings, a base-rollout source) from the evaluation seed,
    cached under runs/banks."""
    log = lambda msg: print(msg, file=sys.stderr)
    if settings.site_demos is not None:
        most = max((settings.site_demos,) + settings.volume_curve)
        return demos.bank(spec, demos.per_site(spec, most), settings.seed + FRESH_BANK_STREAM, log=log)
    if not settings.fresh_bank:
        return main.bank
    config = main.config.replace(train=dict(seed=settings.seed + FRESH_BANK_STREAM), bank=dict(source="base"))
    return offline.offline_bank(config, spec, log=log)[0]


def offline_rollouts(spec, main, settings: EvalSettings) -> int:
    """How many rollouts ``eval_bank`` gives (by arithmetic: a bank still to be collected is not built)."""
    if settings.site_demos is not None:
        return max((settings.site_demos,) + settings.volume_curve) * len(spec.task_ids) * spec.num_sites
    if settings.fresh_bank:
        return plan_bank(main.config.replace(bank=dict(source="base")), spec).rollouts
    return int(bank_lib.num_rollouts(main.bank))


def start_per_task(settings: EvalSettings) -> int | None:
    """How many of the offline bank's rollouts per task and site the deployment starts from (None: all)."""
    if settings.site_demos is not None:
        return settings.site_demos
    return None if settings.start_rollouts < 0 else settings.start_rollouts


def _volume_curve(evaluator: Evaluator, offline: ExperienceBank, spec, settings: EvalSettings, rng, bar) -> list:
    """Success of the frozen EFN and kNN-RAG (of ``settings.methods``) without growth, from the first V offline
    rollouts of each task and site (fewer where the offline bank holds fewer: tasks and sites are drawn per episode),
    for each V of ``settings.volume_curve``: [{method, rollouts: V, stored: rollouts in the bank, summary, ...}]."""
    task_ids, points = list(spec.task_ids), []
    if BASE in settings.methods:  # the base policy reads no bank: one score serves every V
        mrun = evaluator.run(BASE, offline, rng, task_ids=task_ids, episodes_per_task=settings.episodes_per_task,
                             min_waves=settings.min_waves, grow=False)
        base_row = dict(method=BASE, waves=mrun.waves, **report.summarize_run(mrun, task_ids, spec.task_names))
    for v in settings.volume_curve:
        if BASE in settings.methods:
            points.append(dict(base_row, rollouts=v))
        bank = growth.starting_bank(offline, max_vol=max(settings.vol), num_suite_tasks=len(task_ids),
                                    slot_len=spec.horizon, per_task=v, num_sites=spec.num_sites)  # the rows' shape
        for method in (m for m in (KNN_RAG, MAIN) if m in settings.methods):
            bar.set_description(f"{spec.name} {method} V={v}")
            mrun = evaluator.run(method, bank, rng, task_ids=task_ids, episodes_per_task=settings.episodes_per_task,
                                 min_waves=settings.min_waves, grow=False)
            points.append(dict(method=method, rollouts=v, stored=int(bank_lib.num_rollouts(bank)), waves=mrun.waves,
                               retrieval=retrieval_quality(mrun.retrieval),
                               **report.summarize_run(mrun, task_ids, spec.task_names)))
    return points


def load_baselines(spec, methods, templates: dict, env_version=None, log: Callable = print):
    """({name: Baseline} of the baselines in ``methods`` whose checkpoint (``templates[name]``, {suite} allowed)
    loads and fits ``spec``, {name: one-line reason} of those skipped)."""
    loaded, skipped = {}, {}
    for name in (m for m in methods if m in BASELINES):
        policy, why = (None, f"no {name} checkpoint given") if not templates.get(name) else \
            runs.load_baseline(templates[name], spec.name, name, env_version,
                               base=spec.identity.get("base", runs.DEFAULT_BASE))
        if policy is not None:
            try:
                spec.check_shapes(policy.config, f"the {name} checkpoint")
            except UsageError as e:
                policy, why = None, str(e)
        if policy is None:
            skipped[name] = why
            log(f"{spec.name}: {name} skipped: {why}")
        else:
            loaded[name] = Baseline(policy.config, policy.params, policy.bank)
    return loaded, skipped


def evaluate_suite(spec, run: dict, settings: EvalSettings, out_dir: str, *, suite_index: int = 0,
                   baseline_templates: dict | None = None, env_version=None, log: Callable = print) -> dict:
    """Every method of ``settings`` on one suite (``spec``, an ``EnvSpec``) for the trained run ``run``
    (``runs.read_run``), each from the run's offline bank grown live; the per-method summaries, growth curves and
    figures (under ``out_dir/plots``). A baseline's row reads ``baseline_templates[name]`` ({suite} allowed) and is
    skipped, with its reason, where that run is missing or unusable."""
    main, evaluator, offline, start, skipped = _suite_setup(spec, run, settings, baseline_templates or {},
                                                            env_version, log)
    rows = report.method_rows(list(settings.methods), list(settings.vol))
    plot_key = next((k for k, m, _, _ in reversed(rows) if report.is_main(m)), None) or \
        next((k for k, m, _, _ in rows if m == KNN_RAG), None)
    rng = jax.random.fold_in(jax.random.key(settings.seed), suite_index)
    planned = planned_waves(settings.episodes_per_task, len(spec.task_ids), settings.wave_envs, settings.min_waves)
    active = [r for r in rows if r[1] not in skipped]
    bar = _progress(spec.name, planned * len(active) + settings.warmup_waves * sum(r[1] in GROWS for r in active))
    results, method_runs = _score_rows(evaluator, start, spec, settings, rows, skipped, rng, plot_key, bar)
    volume = _volume_curve(evaluator, offline, spec, settings, rng, bar) if settings.volume_curve else []
    bar.close()
    figures = {}
    if settings.plots:
        figures = suite_figures(spec, rows, results, method_runs, plot_key, main.config, out_dir, settings.seed)
        figures.update(_volume_figure(spec, volume, out_dir))
    return dict(checkpoint=run["path"], base=run["base"], identity=spec.identity,
                config=config_lib.to_dict(main.config), tasks=list(spec.task_names), horizon=spec.horizon,
                volume_curve=volume, offline_bank=dict(rollouts=int(bank_lib.num_rollouts(start)),
                                                       steps=int(bank_lib.num_rows(start)),
                                                       per_task=_task_counts(spec, start),
                                                       source="site demonstrations" if settings.site_demos is not None
                                                       else "offline rollouts"),
                waves_planned=planned, methods=results, rows=[r[0] for r in rows], plots=figures)


def _suite_setup(spec, run: dict, settings: EvalSettings, templates: dict, env_version, log: Callable):
    """(the main policy, its ``Evaluator`` with the baselines that load, the offline bank, the bank every method
    starts from, {baseline: why it is skipped}), every check first."""
    main = runs.load_main(run, MAIN in settings.methods)
    spec.check_shapes(main.config, f"checkpoint {run['path']!r}")
    footprint.check_eval_fits(main.config, spec, wave_envs=settings.wave_envs, max_vol=max(settings.vol),
                              offline_rollouts=offline_rollouts(spec, main, settings))
    baselines, skipped = load_baselines(spec, settings.methods, templates, env_version, log)
    offline = eval_bank(spec, main, settings)
    start = growth.starting_bank(offline, max_vol=max(settings.vol), num_suite_tasks=len(spec.task_ids),
                                 slot_len=spec.horizon, retention=settings.retention, seed=settings.seed,
                                 num_sites=spec.num_sites, per_task=start_per_task(settings))
    evaluator = Evaluator(spec.make_env(settings.wave_envs), spec.policy, main.config, main.params,
                          settings.wave_envs, spec.horizon, baselines=baselines,
                          retrieval_temperature=settings.retrieval_temperature or None,
                          relation_token=spec.relation_token)
    return main, evaluator, offline, start, skipped


def _progress(name: str, total: int):
    from tqdm import tqdm

    return tqdm(total=total, unit="wave", dynamic_ncols=True, desc=name, file=sys.stderr)


def _task_counts(spec, bank) -> dict:
    return {n: int(c) for n, c in zip(spec.task_names, growth.suite_counts(bank, list(spec.task_ids)))}


def _score_rows(evaluator: Evaluator, start, spec, settings: EvalSettings, rows, skipped: dict, rng, plot_key,
                bar) -> tuple[dict, dict]:
    """({row key: its result}, {row key: MethodRun}) of every row from the bank ``start`` (a skipped one: why)."""
    task_ids, results, method_runs = list(spec.task_ids), {}, {}

    def on_wave(point):
        if bar.n >= bar.total:
            bar.total += 1
        bar.update(1)
        bar.set_postfix(success=f"{point['success']:.0f}%", stored=point["stored_rollouts"])

    for key, method, label, vol in rows:
        if method in skipped:
            results[key] = dict(label=label, method=method, vol=vol, skipped=skipped[method])
            continue
        bar.set_description(f"{spec.name} {label}")
        mrun = evaluator.run(method, start, rng, task_ids=task_ids, episodes_per_task=settings.episodes_per_task,
                             vol=vol, admit=settings.admit, detector=settings.success_detector,
                             threshold=settings.similarity_threshold, min_waves=settings.min_waves,
                             warmup_waves=settings.warmup_waves, keep_first_wave=(key == plot_key), on_wave=on_wave)
        method_runs[key] = mrun
        results[key] = dict(label=label, method=method, vol=vol, waves=mrun.waves, wall_s=round(mrun.wall_s, 2),
                            curve=mrun.curve, retrieval=retrieval_quality(mrun.retrieval),
                            **report.summarize_run(mrun, task_ids, spec.task_names))
        if mrun.bank is not None:
            results[key]["final_bank"] = dict(rollouts=int(bank_lib.num_rollouts(mrun.bank)),
                                              per_task=_task_counts(spec, mrun.bank))
    return results, method_runs


def _volume_figure(spec, volume: list, out_dir: str) -> dict:
    """{"volume": path relative to ``out_dir``} of the volume curve's figure ({} without a volume curve)."""
    if not volume:
        return {}
    from efn_jax.evaluation import plots

    path = plots.plot_volume_curve(volume, os.path.join(out_dir, "plots", f"{spec.name}_volume.png"),
                                   f"{spec.name}: success vs stored rollouts per task and site (frozen)")
    return {"volume": os.path.relpath(path, out_dir)}


def suite_figures(spec, rows, results, method_runs, plot_key, config: EFNConfig, out_dir: str, seed: int) -> dict:
    """The evaluation's figures for one suite: success vs stored rollouts (every method), the Eq. 13 terms along
    one rollout and the top-k scores vs sampling probabilities of one frame (App. Fig. B.1), and the residual
    arrows in PCA space (EFN). Returns {name: path relative to ``out_dir``}."""
    from efn_jax.evaluation import plots  # matplotlib, only where figures are drawn

    suite, plot_dir, made = spec.name, os.path.join(out_dir, "plots"), {}
    curves = {results[k]["label"]: results[k]["curve"] for k, m, _, _ in rows if k in method_runs and m in GROWS}
    flat = {results[k]["label"]: results[k]["summary"]["success"] for k, m, _, _ in rows
            if k in method_runs and m not in GROWS}
    if curves or flat:
        made["growth"] = plots.plot_growth(curves, os.path.join(plot_dir, f"{suite}_growth.png"),
                                           f"{suite}: success vs stored rollouts (live growth)", flat)
    if plot_key is None or plot_key not in method_runs or method_runs[plot_key].first_wave is None:
        return {k: os.path.relpath(v, out_dir) for k, v in made.items()}
    eps, bank = method_runs[plot_key].first_wave, method_runs[plot_key].first_bank
    label = results[plot_key]["label"]
    success, steps = np.asarray(eps.success), np.asarray(eps.steps)
    info = jax.tree.map(np.asarray, eps.info)
    candidates = np.flatnonzero(success & (steps >= 2))
    e = int(candidates[0]) if len(candidates) else int(np.argmax(steps))
    n = int(steps[e])
    if n >= 2:
        terms = jax.jit(reward_along_rollout, static_argnames="config")(
            eps.tokens[e, :n], bank.tokens[info.row[:n, e]], bank.tokens[info.successor[:n, e]], config=config.reward)
        terms = {k: np.where(info.valid[:n - 1, e], np.asarray(v), np.nan) for k, v in terms.items()}
        made["reward"] = plots.plot_reward_decomposition(
            terms, os.path.join(plot_dir, f"{suite}_reward.png"),
            f"{suite} {label}: Eq. 13 terms along one {'successful ' if success[e] else ''}rollout")
        frame = jnp.asarray(eps.tokens[e, n // 2], jnp.float32)
        instruction = spec.policy.instruction(int(np.asarray(eps.task_id)[e]))
        found = jax.jit(retrieve, static_argnames=("config", "deterministic"))(
            bank, mean_max_key(frame), jnp.asarray(instruction), jax.random.fold_in(jax.random.key(seed), 7),
            config=config.retrieval, deterministic=False)
        made["topk"] = plots.plot_topk(np.asarray(found.topk_scores), np.asarray(found.topk_probs),
                                       os.path.join(plot_dir, f"{suite}_topk.png"),
                                       f"{suite}: top-{config.retrieval.k} scores vs sampling probability (τ="
                                       f"{config.retrieval.temperature})")
    if report.is_main(results[plot_key]["method"]):
        t_idx, e_idx = np.nonzero(np.arange(info.executed.shape[0])[:, None] < steps[None, :])
        pick = np.linspace(0, len(t_idx) - 1, min(400, len(t_idx))).astype(int)
        base = np.asarray(eps.base_actions)[e_idx[pick], t_idx[pick]].reshape(len(pick), -1)
        corrected = info.executed[t_idx[pick], e_idx[pick]].reshape(len(pick), -1)
        made["residual_pca"] = plots.plot_residual_pca(base, corrected,
                                                       os.path.join(plot_dir, f"{suite}_residual_pca.png"),
                                                       f"{suite} {label}: base vs corrected latent actions")
    return {k: os.path.relpath(v, out_dir) for k, v in made.items()}


def _suite_job(make_spec, suite: str, run: dict, settings: EvalSettings, out_dir: str, suite_index: int,
               templates: dict, env_version) -> tuple[dict, str]:
    """One suite's evaluation and the device's name (in this process, or as a worker of ``evaluate``)."""
    import warnings

    warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
    t0 = time.time()
    try:
        spec = make_spec(suite, run["tasks"], base=run["base"])
    except (ValueError, ImportError) as e:  # an unknown task or backend, a missing optional package
        raise UsageError(str(e)) from None
    result = evaluate_suite(spec, run, settings, out_dir, suite_index=suite_index, baseline_templates=templates,
                            env_version=env_version, log=lambda msg: print(msg, file=sys.stderr))
    result["wall_s"] = round(time.time() - t0, 1)
    return result, device_name()


def evaluate(make_spec: Callable, plan, settings: EvalSettings, out_dir: str, *, suite_order=None,
             baseline_templates: dict | None = None, env_version=None, jobs: int = 1, command: str = "") -> dict:
    """The whole evaluation (``eval.py``): every (suite, run) of ``plan`` (``runs.plan_suites``), its Table 1,
    written to ``out_dir`` as results.json, results.md and plots/. ``baseline_templates``: {baseline: run
    template}. ``make_spec(suite, tasks)`` gives each suite's
    EnvSpec (picklable, e.g. ``functools.partial(envs.spec, physics="jax")``); ``suite_order`` (default: the
    plan's) numbers the suites for their key streams. ``jobs`` > 1 evaluates up to that many suites at once in
    worker processes (each compiles on its own; the results are those of one process); each worker gets
    0.9 / jobs of the GPU memory unless XLA_PYTHON_CLIENT_MEM_FRACTION is set."""
    os.makedirs(out_dir, exist_ok=True)
    order = list(suite_order or [s for s, _ in plan])
    templates = dict(baseline_templates or {})
    job_args = [(make_spec, s, run, settings, out_dir, order.index(s), templates, env_version) for s, run in plan]
    t0 = time.time()
    if jobs > 1 and len(plan) > 1:
        outputs = _in_workers(job_args, min(jobs, len(plan)))
    else:
        outputs = [_suite_job(*a) for a in job_args]
    suites = {s: out for (s, _), (out, _) in zip(plan, outputs)}
    results = dict(command=command, device=outputs[0][1], settings=settings.record(), suites=suites,
                   average={k: report.average(suites, k) for k in report.row_keys(suites)})
    results["table"] = tab = report.table(results)
    results["wall_s"] = round(time.time() - t0, 1)
    with open(os.path.join(out_dir, "results.json"), "w") as f:
        json.dump(report.jsonable(results), f, indent=1)
        f.write("\n")
    with open(os.path.join(out_dir, "results.md"), "w") as f:
        f.write(report.results_markdown(results, tab))
    return results


def _in_workers(job_args, workers: int):
    """``_suite_job`` of every entry in ``workers`` spawned processes (JAX does not survive a fork); this process
    never touches the accelerator, whose memory the workers need."""
    import concurrent.futures
    import multiprocessing

    old = os.environ.get("XLA_PYTHON_CLIENT_MEM_FRACTION")
    os.environ.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / workers:.3f}")
    try:
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = [pool.submit(_suite_job, *a) for a in job_args]
            try:
                return [f.result() for f in futures]
            except concurrent.futures.process.BrokenProcessPool:
                raise UsageError("an evaluation worker died (out of memory?); see its messages above") from None
    finally:
        if old is None:
            os.environ.pop("XLA_PYTHON_CLIENT_MEM_FRACTION", None)
