"""Finding and reading the run directories ``efn_jax.running.experiment.train`` writes, for evaluation.

A run directory holds ``config.json`` (the config, and the identity of the env spec it trained on: suite, tasks,
env version, physics) and ``policy/``, the exported policy with its offline bank. It covers one suite, or every
suite when it was trained on all of them (``all_suites``). Paths may name ``{suite}``: ``runs/efn-{suite}`` reads
runs/efn-spatial, runs/efn-object, ... for per-suite runs. Nothing here needs JAX except loading a policy.
"""
from __future__ import annotations

import json
import os
from typing import Sequence

from efn_jax import learners
from efn_jax.errors import UsageError
from efn_jax.running.checkpoint import CheckpointError, LoadedPolicy, load_policy

def resolve(template: str, suite: str) -> str:
    return template.replace("{suite}", suite)


def read_run_config(run_dir: str) -> dict:
    """The config.json ``experiment.train`` wrote into ``run_dir``."""
    path = os.path.join(run_dir, "config.json")
    try:
        with open(path) as f:
            saved = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"{path!r} cannot be read ({e})") from None
    if not isinstance(saved, dict) or "config" not in saved:
        raise UsageError(f"{path!r} is not a training run's config.json")
    return saved


def check_env_version(saved: dict, env_version, where: str) -> None:
    """A policy trained on other envs reads other tokens or latent coordinates: refuse it. ``env_version``: the
    version the envs are, or a tuple of the versions whose runs they serve (the current one last)."""
    accepted = env_version if isinstance(env_version, tuple) else (env_version,)
    trained = saved.get("env_version")
    if trained not in accepted:
        said = f"env version {trained}" if trained is not None else "an env version that was not recorded"
        raise UsageError(f"{where} was trained on {said}; these envs are env version {accepted[-1]} (retrain it)")


def _is_policy(file: str) -> bool:
    try:
        with open(file) as f:
            return json.load(f).get("format") == "efn_jax.policy"
    except (OSError, ValueError, AttributeError):
        return False


DEFAULT_BASE = "scripted"  # the base policy of a run whose spec identity names none


def read_run(path: str, env_version=None) -> dict:
    """``{"path", "policy": dir, "suite": str|None, "tasks": str|None, "base", "sites"}`` for a run directory (or an
    exported policy directory inside one); "sites" is the run's [first, count], None (one fixed scene) or "unknown" (no
    run config.json beside the policy). Raises UsageError when there is no exported policy, or when the run recorded an
    env version other than ``env_version`` (None: not checked)."""
    if not os.path.exists(path):
        raise UsageError(f"no checkpoint at {path!r} (expected a train.py run directory with config.json and policy/)")
    if os.path.isfile(os.path.join(path, "policy", "config.json")):
        policy, run_dir = os.path.join(path, "policy"), path
    elif os.path.isfile(os.path.join(path, "config.json")) and _is_policy(os.path.join(path, "config.json")):
        policy, run_dir = path, os.path.dirname(os.path.abspath(path))
    else:
        raise UsageError(f"{path!r} holds no exported policy (no policy/config.json: the training run did not finish?)")
    suite = tasks = None
    base, sites = DEFAULT_BASE, "unknown"
    if os.path.isfile(os.path.join(run_dir, "config.json")):
        saved = read_run_config(run_dir)
        suite, tasks, base = saved.get("suite"), saved.get("tasks"), saved.get("base", DEFAULT_BASE)
        sites = trained_sites(saved)
        if env_version is not None:
            check_env_version(saved, env_version, repr(path))
    return dict(path=path, policy=policy, suite=suite, tasks=tasks, base=base, sites=sites)


def trained_sites(saved: dict) -> list | None:
    """The deployment sites a run trained at, [first, count] (its spec identity's ``overrides``), or None: one
    fixed scene."""
    overrides = saved.get("overrides")
    sites = overrides.get("sites") if isinstance(overrides, dict) else None
    return list(sites) if isinstance(sites, (list, tuple)) else None


def check_sites(run: dict, sites: str, what: str = "checkpoint") -> str | None:
    """None when ``run`` may be evaluated at ``sites`` (eval.py's --sites: none, train, heldout, ...), else why not:
    a run trained at one fixed scene knows no site shift (its policy and bank hold none), so no site evaluation
    measures what it learned. A run whose sites are unknown passes."""
    if sites == "none" or run.get("sites"):
        return None
    return (f"{what} {run['path']!r} was trained without deployment sites, so --sites {sites} does not match it: "
            "evaluate it with --sites none, or train one with train.py --sites train")


def check_base(run: dict, base: str | None, what: str = "checkpoint") -> str | None:
    """None when ``run`` was trained on the base policy ``base`` (None: any), else why not (one line)."""
    if base is None or run["base"] == base:
        return None
    return (f"{what} {run['path']!r} was trained on the {run['base']} base policy, not the {base} one: its tokens "
            f"and latent actions are another policy's (train one with train.py --base {base})")


def check_suite(run: dict, suite: str, what: str, all_suites: str = "all") -> str | None:
    """None when ``run`` is for ``suite`` (or for every suite), else why not."""
    if run["suite"] in (None, all_suites) or run["suite"] == suite:
        return None
    return f"{what} {run['path']!r} was trained on suite {run['suite']!r}, not {suite!r}"


def plan_suites(template: str, suites: Sequence[str] | None, known: Sequence[str], *, env_version=None,
                all_suites: str = "all") -> list[tuple[str, dict]]:
    """[(suite, run)] to evaluate: ``suites`` (checked against ``known``), else every known suite whose directory
    exists for a ``{suite}`` template, else the run's own suite (every known one for a run over all suites)."""
    if suites:
        bad = [s for s in suites if s not in known]
        if bad:
            raise UsageError(f"unknown suite(s) {', '.join(bad)}; valid: {', '.join(known)}")
        suites = [s for s in known if s in suites]
    elif "{suite}" in template:
        suites = [s for s in known if os.path.exists(resolve(template, s))]
        if not suites:
            raise UsageError(f"no checkpoint matches {template!r} for any suite ({', '.join(known)})")
    else:
        own = read_run(template, env_version)["suite"]
        if own is None:
            raise UsageError(f"cannot tell the suite of {template!r} (no run config.json); name the suites")
        if own != all_suites and own not in known:
            raise UsageError(f"checkpoint {template!r} names unknown suite {own!r}")
        suites = list(known) if own == all_suites else [own]
    plan = []
    for suite in suites:
        run = read_run(resolve(template, suite), env_version)
        why = check_suite(run, suite, "checkpoint", all_suites)
        if why:
            raise UsageError(why)
        plan.append((suite, run))
    return plan


def default_out(template: str) -> str:
    """``<run>/eval``, or ``<parent>/<name with {suite} -> all>/eval`` for a template."""
    if "{suite}" not in template:
        return os.path.join(template, "eval")
    parent, name = os.path.split(os.path.normpath(template))
    return os.path.join(parent, name.replace("{suite}", "all"), "eval")


def sibling_template(template: str, name: str) -> str:
    """``<template's parent>/<name>-{suite}``: where a baseline run lives by default (e.g. resact-{suite})."""
    return os.path.join(os.path.dirname(os.path.normpath(template)), f"{name}-{{suite}}")


def load_main(run: dict, needs_retrieval: bool) -> LoadedPolicy:
    """The run's exported policy; an EFN one when ``needs_retrieval``."""
    try:
        loaded = load_policy(run["policy"])
    except CheckpointError as e:
        raise UsageError(str(e)) from None
    if needs_retrieval and not loaded.config.method.inputs.retrieval:
        trained = learners.of(loaded.config).declaration
        raise UsageError(f"checkpoint {run['path']!r} is a {trained.style} policy (trained with {trained.train_flag}); "
                         f"pass it as the {trained.name} baseline and give an EFN checkpoint")
    return loaded


def load_baseline(template: str, suite: str, name: str, env_version=None, all_suites: str = "all",
                  base: str | None = None):
    """(the baseline ``name``'s policy, None) or (None, one-line reason it is skipped): the run at ``template``
    must have trained that learner (``config.method.learner``) on the base policy ``base`` (None: any)."""
    path = resolve(template, suite)
    try:
        run = read_run(path, env_version)
    except UsageError as e:
        return None, str(e)
    why = check_suite(run, suite, f"{name} checkpoint", all_suites) or check_base(run, base, f"{name} checkpoint")
    if why:
        return None, why
    try:
        loaded = load_policy(run["policy"])
    except CheckpointError as e:
        return None, str(e)
    trained, wanted = learners.of(loaded.config), learners.get(name)
    if trained is not wanted:
        return None, (f"{path!r} trained learner {trained.name!r}: a {name} baseline is trained with train.py "
                      f"{wanted.declaration.train_flag}")
    return loaded, None
