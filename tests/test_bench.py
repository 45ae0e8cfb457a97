"""The benchmarks (bench/) and probes (bench/probes/) run: each one's ``--quick`` mode as a subprocess (tiny sizes on
the CPU), which must exit 0 and write its output files into a temporary folder. The ones whose --quick takes more
than ~15 s on a 2-core CPU are marked slow (``make test-all`` runs them)."""
from __future__ import annotations

import glob
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SLOW = pytest.mark.slow

# script -> (arguments after --quick, with {tmp} for the output folder; the files it must write there)
QUICK = {
    "bench/retrieval.py": (["--out", "{tmp}/retrieval.json"], ["retrieval.json", "retrieval.txt"]),
    "bench/similarity.py": (["--out", "{tmp}/similarity.json"], ["similarity.json", "similarity.txt"]),
    "bench/env_throughput.py": (["--out", "{tmp}/env.json", "--md", "{tmp}/env.md"], ["env.json", "env.md"]),
    "bench/train_throughput.py": (["--out", "{tmp}/tt.json", "--md", "{tmp}/tt.md"], ["tt.json", "tt.md"]),
    "bench/act_latency.py": (["--out", "{tmp}/act.json", "--md", "{tmp}/act.md"], ["act.json", "act.md"]),
    "bench/scaling.py": (["--out", "{tmp}/scaling.json", "--md", "{tmp}/scaling.md"], ["scaling.json", "scaling.md"]),
    "bench/warp_step.py": (["--out", "{tmp}/warp.json", "--md", "{tmp}/warp.md"], ["warp.json", "warp.md"]),
    "bench/base_success.py": (["--out", "{tmp}/base.json", "--md", "{tmp}/base.md"], ["base.json", "base.md"]),
    "bench/results_md.py": (["--out", "{tmp}/RESULTS.md"], ["RESULTS.md"]),
    "bench/probes/critic_action_view.py": (["--out", "{tmp}/cav.json", "--md", "{tmp}/cav.md"], ["cav.json", "cav.md"]),
    "bench/probes/hlo_copies.py": (["--out", "{tmp}/copies.json", "--md", "{tmp}/copies.md"],
                                   ["copies.json", "copies.md"]),
    "bench/probes/kernel_jaxprs.py": (["--out", "{tmp}/jaxprs.md"], ["jaxprs.md"]),
    "bench/probes/learning_curve.py": (["--out", "{tmp}/curve.png"], ["curve.png"]),
    "bench/probes/optimizer_layout.py": (["--out", "{tmp}/opt.json", "--md", "{tmp}/opt.md"], ["opt.json", "opt.md"]),
    "bench/probes/replay_insert.py": (["--out", "{tmp}/insert.json", "--md", "{tmp}/insert.md"],
                                      ["insert.json", "insert.md"]),
    "bench/probes/residual_bc.py": (["--out", "{tmp}/bc.json"], ["bc.json"]),
    "bench/probes/residual_ceiling.py": (["--out", "{tmp}/ceiling.json"], ["ceiling.json"]),
    "bench/probes/reward_alignment.py": (["--out", "{tmp}/alignment.json"], ["alignment.json"]),
    "bench/probes/sinkhorn_bf16_precision.py": (["--out", "{tmp}/bf16.md"], ["bf16.md"]),
    "bench/probes/site_correction.py": (["--out", "{tmp}/site.json"], ["site.json"]),
    "bench/probes/site_bc.py": (["--out", "{tmp}/site_bc.json"], ["site_bc.json"]),
    "bench/site_learning.py": (["--label", "quick", "--out", "{tmp}/sl.json", "--work_dir", "{tmp}/work"],
                               ["sl.json", "sl.md"]),
    "bench/probes/retrieval_keys.py": (["--out", "{tmp}/keys.json"], ["keys.json"]),
    "bench/probes/step_profile.py": (["--out", "{tmp}/profile.json", "--md", "{tmp}/profile.md"],
                                     ["profile.json", "profile.md"]),
}
# measured --quick wall times on a 2-core CPU (empty compilation cache) above ~7 s
SLOW_SCRIPTS = {
    "bench/retrieval.py", "bench/similarity.py", "bench/probes/replay_insert.py", "bench/env_throughput.py", "bench/train_throughput.py", "bench/act_latency.py",
    "bench/scaling.py", "bench/warp_step.py", "bench/base_success.py", "bench/probes/critic_action_view.py",
    "bench/probes/optimizer_layout.py", "bench/probes/residual_bc.py", "bench/probes/residual_ceiling.py",
    "bench/probes/reward_alignment.py", "bench/probes/step_profile.py", "bench/probes/site_correction.py",
    "bench/probes/retrieval_keys.py", "bench/probes/site_bc.py", "bench/site_learning.py",
}
NOT_BENCHMARKS = {"bench/_util.py", "bench/brax_compat.py", "bench/tables.py"}  # helpers (tables: results_md's)


def _params():
    return [pytest.param(script, marks=[SLOW] if script in SLOW_SCRIPTS else [], id=os.path.basename(script))
            for script in QUICK]


@pytest.mark.parametrize("script", _params())
def test_quick_mode_runs_and_writes_its_outputs(script, tmp_path):
    args, outputs = QUICK[script]
    cmd = [sys.executable, script, "--quick", *(a.format(tmp=tmp_path) for a in args)]
    # this checkout's library, whichever checkout the environment installed
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [ROOT, os.environ.get("PYTHONPATH")])))
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    for name in outputs:
        path = tmp_path / name
        assert path.is_file() and path.stat().st_size > 0, f"{script} --quick did not write {name}"


def test_every_benchmark_and_probe_has_a_quick_check():
    scripts = {os.path.relpath(p, ROOT) for pattern in ("bench/*.py", "bench/probes/*.py")
               for p in glob.glob(os.path.join(ROOT, pattern))}
    assert scripts - NOT_BENCHMARKS == set(QUICK)


def test_no_script_reaches_the_command_lines():
    """The benchmarks use the library (efn_jax.running.experiment, ...), never train.py or eval.py as modules."""
    pattern = re.compile(r"^\s*(import (train|eval)\b|from (train|eval) import)|spec_from_file_location|"
                         r"import_module\(|[\"'](train|eval)\.py[\"']", re.M)
    for path in glob.glob(os.path.join(ROOT, "bench", "**", "*.py"), recursive=True):
        with open(path) as f:
            assert not pattern.search(f.read()), os.path.relpath(path, ROOT)


def test_gpu_queue_lists_every_part_within_ten_minutes():
    proc = subprocess.run(["bash", "bench/gpu_queue.sh", "list"], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    totals = dict(re.findall(r"^(\w+) \(steps' limits sum to (\d+) s\):$", proc.stdout, re.M))
    from efn_jax.config import ABLATIONS, LEARNER_SETTINGS

    tables = {f"t1_{suite}_s{seed}_{what}" for suite in ("object", "long") for seed in range(3)
              for what in (*LEARNER_SETTINGS, "eval")}
    tables |= {f"growth_object_s{seed}" for seed in range(3)}
    tables |= {f"abl_object_{name}_s{seed}" for name in ABLATIONS for seed in range(3)}  # every ablation, 3 seeds
    demos = {f"demo_{suite}_{what}" for suite in ("object", "long") for what in ("train", "dep", "dep2", "resact", "eval",
                                                                                 "eval2")} | {"demo_object_dense"} \
        | {f"demo_object_{v}_{w}" for v in ("noteacher", "copy") for w in ("train", "dep")}
    assert set(totals) == tables | demos | {"tt256", "tt256_cb", "tt1024", "tt4096", "profile", "kernels", "warp",
                                            "dependence", "sites_train", "sites_eval", "sites_resact", "sites_vol",
                                            "sites_check", "base_sites"} | {f"bc_{suite}_{what}" for suite in ("spatial", "object",
                                                                                            "goal", "long")
                                                             for what in ("train", "eval")}
    # the site-demonstration runs first (experience that carries the correction), then the paper's tables
    order = list(totals)
    assert order[:len(demos)] == [p for p in totals if p in demos]
    assert order[len(demos):len(demos) + len(tables)] == [p for p in totals if p in tables]
    assert all(int(t) <= 570 for t in totals.values()), totals  # + install and packing < 600 s
    bad = subprocess.run(["bash", "bench/gpu_queue.sh", "no_such_part"], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and "usage" in bad.stderr
    for script in glob.glob(os.path.join(ROOT, "bench", "*.sh")):
        assert subprocess.run(["bash", "-n", script]).returncode == 0, script
