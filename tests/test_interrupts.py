"""Ctrl-C in a real process (efn_jax.running.interrupts): a script whose loop runs compiled chunks of a few tenths of a
second gets SIGINT from this test. The first signal stops it at the next chunk boundary; the second exits at once
with status 130, without a traceback, even while the main thread waits for XLA, and runs the clean-ups; where
nothing is unsaved the first signal already exits; without ``exit_at_once`` the second raises KeyboardInterrupt."""
import os
import signal
import subprocess
import sys
import textwrap
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = textwrap.dedent("""
    import importlib.util, os, sys, time
    import jax, jax.numpy as jnp

    mode, scratch, module = sys.argv[1], sys.argv[2], sys.argv[3]
    spec = importlib.util.spec_from_file_location("interrupts", module)  # alone: the package's imports cost seconds
    interrupts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(interrupts)
    Interrupts = interrupts.Interrupts
    chunk = jax.jit(lambda x: jax.lax.fori_loop(0, 3_000_000, lambda i, x: x * 1.0000001 + 1e-9, x))
    chunk(jnp.ones(())).block_until_ready()
    w = jnp.eye(1024) * 0.5
    long = jax.jit(lambda x: jax.lax.fori_loop(0, 2_000, lambda i, x: jnp.tanh(x @ w), x))  # outlasts the test
    os.makedirs(scratch)
    try:
        with Interrupts(exit_at_once=mode != "soft") as stop:
            with stop.cleanup(lambda: os.rmdir(scratch)):
                print("ready", flush=True)
                for i in range(10_000):
                    if mode == "blocked" and i == 3:
                        print("in xla", flush=True)
                        long(jnp.ones((1024, 1024))).block_until_ready()   # only the watcher thread can act
                    chunk(jnp.ones(())).block_until_ready()
                    stop.unsaved(mode != "nothing")
                    if stop.requested and mode != "soft":  # soft: only KeyboardInterrupt ends the loop
                        print(f"stopped at chunk boundary {i}", flush=True)
                        sys.exit(130)
    except KeyboardInterrupt:
        print("KeyboardInterrupt", flush=True)
        sys.exit(7)
""")


def start(tmp_path, mode):
    script = tmp_path / "loop.py"
    script.write_text(SCRIPT)
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, str(script), mode, str(tmp_path / "scratch"),
                             os.path.join(ROOT, "efn_jax", "running", "interrupts.py")], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline().strip() == "ready", proc.communicate()[1][-2000:]
    if mode == "blocked":
        assert proc.stdout.readline().strip() == "in xla"
    time.sleep(0.3)  # a few chunks in (the "blocked" mode: inside the long computation)
    return proc


def signal_and_wait(proc, gaps=(), timeout=30):
    """SIGINT, then one more after each of ``gaps`` seconds: (status, stdout, stderr, seconds from the first)."""
    t0 = time.time()
    proc.send_signal(signal.SIGINT)
    for gap in gaps:
        time.sleep(gap)
        proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out, err, time.time() - t0


def test_the_first_sigint_stops_at_the_next_chunk_boundary(tmp_path):
    code, out, err, took = signal_and_wait(start(tmp_path, "chunks"))
    assert code == 130 and "stopped at chunk boundary" in out and "Traceback" not in err, err
    assert "stopping at the next chunk boundary" in err and took < 5
    assert (tmp_path / "scratch").is_dir()  # a stop the loop handles runs no clean-up


def test_a_second_sigint_exits_at_once_while_xla_runs(tmp_path):
    code, out, err, took = signal_and_wait(start(tmp_path, "blocked"), gaps=(0.3,))
    assert code == 130 and "stopped at chunk boundary" not in out and "Traceback" not in err, err
    assert took < 3, took  # the long computation had most of its time left
    assert not (tmp_path / "scratch").exists()  # the clean-up ran


def test_with_nothing_unsaved_the_first_sigint_exits(tmp_path):
    code, out, err, took = signal_and_wait(start(tmp_path, "nothing"))
    assert code == 130 and "nothing to save" in err and "stopped at chunk boundary" not in out, err


def test_without_exit_at_once_the_second_raises_keyboard_interrupt(tmp_path):
    code, out, err, _ = signal_and_wait(start(tmp_path, "soft"), gaps=(0.3,))
    assert code == 7 and "KeyboardInterrupt" in out, (out, err)
