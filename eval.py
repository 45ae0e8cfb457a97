"""Frozen evaluation with live experience growth, the baselines, and the paper's Table 1 (Sec. 4, App. B.4).

    python eval.py --checkpoint runs/spatial-default-s0                  # the run's own suite, all methods
    python eval.py --checkpoint 'runs/efn-{suite}' --suites spatial,object,goal,long \\
        --baseline_checkpoints 'resact=runs/resact-{suite}' --out runs/eval

Every weight is frozen: the actor is deterministic (scale * tanh of the mean) and retrieval takes the argmax of
the instruction-filtered, efficiency-weighted score (``--retrieval_temperature`` > 0 samples instead). Episodes
run in waves of ``--wave_envs`` batched envs; after each wave the successful rollouts are appended to the bank
(``--admit all``: every rollout) under the per-task cap ``--vol`` with ``--retention``. Methods (rows):

    base      the frozen base policy
    knn_rag   execute the stored latent action of the nearest bank step (fallback: the base action); it grows
              the bank under the largest --vol
    resact    residual SAC without retrieval on the env reward (a ``train.py --method resact`` or --no_retrieval
              checkpoint)
    r2a       residual SAC whose actor and critic read a learned retrieval context over the same bank, on the env
              reward (``train.py --method r2a``); it grows the bank under the largest --vol, as kNN-RAG
    gcttt     a goal-conditioned residual whose head takes a few behaviour-cloning steps on its replay before each
              episode, then returns to its trained weights (``train.py --method gcttt``)
    efn       EFN, one row per --vol

A checkpoint is a ``train.py`` run directory (``config.json`` naming its suite, and ``policy/``, the exported policy
with its offline bank) and covers one suite, or every suite when it was trained with ``--suite all``. For per-suite runs
put ``{suite}`` in the path: ``--checkpoint runs/efn-{suite}`` reads runs/efn-spatial, runs/efn-object, ... Without
``--suites`` the suites are those whose directory exists (a plain path: its own suite). A baseline's checkpoint
(``--baseline_checkpoints resact=DIR,r2a=DIR,gcttt=DIR``) defaults to ``<checkpoint's parent>/<name>-{suite}``; a
missing or unusable one skips that row with a one-line reason. ``--warmup_waves N`` lets the bank grow towards Vol
before anything is scored. ``--jobs N`` evaluates up to N suites at once in worker processes. Output (default
``<checkpoint>/eval``, or ``<parent>/<name with {suite} -> all>/eval`` for a template): results.md, results.json,
plots/*.png.
"""
from __future__ import annotations

import argparse
import functools
import os
import shlex
import sys

from efn_jax.errors import UsageError

SITES = ("none", "train", "heldout", "heldout2")


def _csv(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


# The EvalSettings fields eval.py offers as flags: (field, what it is; the default and choices come from the library)
SETTING_FLAGS = (
    ("episodes_per_task", "at least this many episodes per task"),
    ("wave_envs", "envs per wave; the bank grows after each wave"),
    ("min_waves", "at least this many scored waves per method"),
    ("warmup_waves", "growth methods: unscored waves that only grow the bank first (own key stream)"),
    ("admit", "which finished rollouts live growth appends"),
    ("retention", "which rollout a task at its cap replaces"),
    ("success_detector", "growth's success flag: the env's, or App. C.1's final-frame similarity detector"),
    ("similarity_threshold", "Sinkhorn similarity the similarity detector needs"),
    ("retrieval_temperature", "EFN retrieval: 0 = argmax; > 0 samples softmax(score / T) over the top-k"),
    ("seed", "evaluation seed"),
    ("start_rollouts", "the bank starts with at most this many offline rollouts per task and site (-1: all)"))


def parse_args(argv=None):
    import envs
    from efn_jax.evaluation.pipeline import BASELINES, CHOICES, METHODS, EvalSettings
    from efn_jax.running import cli

    defaults = EvalSettings()
    p = cli.Parser(prog="eval.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="train.py run directory; may contain {suite} (see above)")
    p.add_argument("--suites", default=None, help=f"comma list of {','.join(envs.list_suites())} (default: every "
                   "suite whose checkpoint exists)")
    p.add_argument("--methods", default=",".join(defaults.methods), help=f"comma list of {','.join(METHODS)} "
                   "(default: %(default)s)")
    p.add_argument("--vol", default=",".join(map(str, defaults.vol)), help="per-task bank caps in rollouts, one EFN "
                   "row each (default: %(default)s)")
    cli.field_flags(p, defaults, SETTING_FLAGS, CHOICES)
    p.add_argument("--site_demos", type=int, default=None, metavar="N", help=cli.SITE_DEMOS_HELP + ", collected at "
                   "the evaluated sites by the suite's demonstrator; every evaluated site holds N, and --volume_curve "
                   "then counts them (default: none)")
    p.add_argument("--out", default=None, help="output directory (default: <checkpoint>/eval)")
    p.add_argument("--baseline_checkpoints", default=None, help="comma list of name=path ({suite} allowed); "
                   f"name: {', '.join(BASELINES)} (default: <checkpoint's parent>/<name>-{{suite}})")
    p.add_argument("--no_plots", action="store_true", help="skip the PNG figures")
    p.add_argument("--dependence", action="store_true", help="instead of Table 1: does the EFN policy read its "
                   "retrieved experience? (its real bank against shuffled, other-task and empty ones and the current "
                   "frame as context; efn_jax.evaluation.dependence), written as dependence.md and dependence.json")
    p.add_argument("--physics", default="jax", help="MJX backend of the env's physics step: jax or warp (warp needs "
                   "warp-lang; default: %(default)s)")
    p.add_argument("--sites", default="none", choices=SITES, help="deployment sites of the envs: none (one fixed "
                   "scene), train (the sites site-trained policies train on), heldout or heldout2 (two ranges of sites "
                   "no policy trained on; the bank is then collected there, as --fresh_bank; default: %(default)s)")
    p.add_argument("--site_count", type=int, default=None, help="use only the first N sites of --sites (a deployment "
                   "of one site grows its own bank fastest; default: all of them)")
    p.add_argument("--base", default=None, choices=envs.BASES, help="the frozen base policy the checkpoints must have "
                   "trained on (default: the run's own, from its config.json)")
    p.add_argument("--fresh_bank", action="store_true", help="start from a bank of base-policy rollouts collected "
                   "at the evaluated envs instead of the policy's own offline bank")
    p.add_argument("--volume_curve", default="", help="comma list of V: also score EFN and kNN-RAG frozen, without "
                   "growth, from a bank of V rollouts per task and site (e.g. 0,1,2,4,8,16,32,64)")
    p.add_argument("--jobs", type=int, default=1, help="evaluate up to this many suites at once, one worker "
                   "process each (default: %(default)s)")
    args = p.parse_args(argv)
    if args.jobs <= 0:
        p.error(f"--jobs must be positive, got {args.jobs}")
    if args.site_count is not None and args.site_count < 1:
        p.error(f"--site_count must be positive, got {args.site_count}")
    if args.site_demos is not None and args.site_demos < 0:
        p.error(f"--site_demos must be >= 0, got {args.site_demos}")
    return args


def parse_vols(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(v) for v in _csv(text))
    except ValueError:
        raise UsageError(f"--vol must be a comma list of positive integers, got {text!r}") from None


def baseline_templates(args) -> dict:
    """{baseline: run template} from --baseline_checkpoints, each missing one at its default sibling path."""
    from efn_jax.evaluation.pipeline import BASELINES
    from efn_jax.running import runs

    given = {}
    for item in _csv(args.baseline_checkpoints or ""):
        name, sep, path = (x.strip() for x in item.partition("="))
        if not sep or not path:
            raise UsageError(f"--baseline_checkpoints entries are name=path, got {item!r}")
        if name not in BASELINES:
            raise UsageError(f"unknown baseline {name!r} in --baseline_checkpoints; valid: {', '.join(BASELINES)}")
        given[name] = path
    return {name: given.get(name) or runs.sibling_template(args.checkpoint, name) for name in BASELINES}


def settings_from(args):
    from efn_jax.evaluation import pipeline

    try:
        curve = tuple(int(v) for v in _csv(args.volume_curve))
    except ValueError:
        raise UsageError(f"--volume_curve must be a comma list of integers, got {args.volume_curve!r}") from None
    return pipeline.EvalSettings(methods=tuple(_csv(args.methods)), vol=parse_vols(args.vol),
                                 plots=not args.no_plots,
                                 fresh_bank=args.fresh_bank or args.sites in ("heldout", "heldout2"),
                                 volume_curve=curve, site_demos=args.site_demos,
                                 **{name: getattr(args, name) for name, _ in SETTING_FLAGS})


def make_spec(args):
    """``envs.spec`` for the flags (picklable, for worker processes)."""
    import envs

    if args.sites == "none":
        if args.site_count is not None:
            raise UsageError("--site_count needs --sites train or heldout")
        return functools.partial(envs.spec, physics=args.physics)
    first, count = dict(train=envs.sites.TRAIN_SITES, heldout=envs.sites.HELD_OUT_SITES,
                        heldout2=envs.sites.HELD_OUT_SITES_2)[args.sites]
    if args.site_count is not None and not 1 <= args.site_count <= count:
        raise UsageError(f"--site_count must be in [1, {count}] for --sites {args.sites}, got {args.site_count}")
    return functools.partial(envs.spec, physics=args.physics, sites=(first, args.site_count or count))


def run(args, argv) -> int:
    import envs
    from efn_jax.evaluation import dependence, pipeline, report
    from efn_jax.running import runs

    settings = settings_from(args)
    templates = baseline_templates(args)
    plan = runs.plan_suites(args.checkpoint, _csv(args.suites) if args.suites else None, envs.list_suites(),
                            env_version=envs.READS_VERSIONS, all_suites=envs.ALL)
    for _, run_ in plan:
        if why := runs.check_base(run_, args.base) or runs.check_sites(run_, args.sites):
            raise UsageError(why)
    out_dir = args.out or runs.default_out(args.checkpoint)
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as e:
        raise UsageError(f"output directory {out_dir!r} cannot be created: {e.strerror}") from None
    command = "python eval.py " + shlex.join(argv)
    if args.dependence:
        results = dependence.evaluate(make_spec(args), plan, settings, out_dir, suite_order=envs.list_suites(),
                                      command=command)
        print(dependence.markdown(results))
        return 0
    results = pipeline.evaluate(make_spec(args), plan, settings, out_dir, suite_order=envs.list_suites(),
                                baseline_templates=templates, env_version=envs.READS_VERSIONS, jobs=args.jobs,
                                command=command)
    print(report.format_console(results["table"]))
    print(f"wrote {os.path.join(out_dir, 'results.md')}, results.json and "
          f"{sum(len(s['plots']) for s in results['suites'].values())} plots in {results['wall_s']:.0f}s")
    return 0


def run_interruptible(args, argv) -> int:
    """``run`` where Ctrl-C ends the evaluation at once with status 130 (nothing of it is kept)."""
    from efn_jax.running.interrupts import Interrupts

    with Interrupts(exit_at_once=True):
        return run(args, argv)


def main(argv=None) -> int:
    from efn_jax.running import cli

    # every setting is checked before a checkpoint is read or an env is built
    return cli.main("eval.py", parse_args, settings_from, run_interruptible, argv)


if __name__ == "__main__":
    sys.exit(main())
