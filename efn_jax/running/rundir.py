"""The training run directory before and while a run writes it: what it already holds and whether this run may
start or resume there, and metrics.jsonl, rewritten atomically (``efn_jax.running.atomic``: written beside, then renamed
over), so that a run stopped at any moment leaves files that agree with each other.

    found = rundir.inspect("runs/x")                   # reads only
    rundir.check_start(found, resume=False)            # refuses a finished, interrupted or foreign directory
    rundir.write_config(config, spec, "runs/x", record)   # once per run, the config as it trains
    log = rundir.MetricsLog("runs/x/metrics.jsonl", rows)
    log.add(row)                                       # the whole file rewritten, then renamed into place

config.json is the first file a run writes of its own, once its offline bank is ready (bank/, collected first where
it is missing) and the run has calibrated on it (``efn_jax.running.calibration``): a directory holding bank/ alone is
a run stopped before then, which may start over there. metrics.jsonl holds one row per finished epoch, oldest first;
a run interrupted mid-epoch adds a last row marked ``"partial"`` for the part it trained (the checkpoint it saved
holds the same state). A resumed run keeps the rows up to the checkpoint it resumes from (``rows_to_resume``): rows
logged after it are trained again, and a partial row is merged into its epoch's row when that epoch ends
(``efn_jax.running.train_loop``). A bank that grows in training is saved beside the checkpoints, stamped with the one
it belongs to (``save_grown_bank``, ``grown_bank``).
"""
from __future__ import annotations

import dataclasses
import json
import os
import tempfile

from efn_jax import config as config_lib
from efn_jax.errors import UsageError
from efn_jax.memory import bank as bank_lib
from efn_jax.memory import bank_io
from efn_jax.running import checkpoint
from efn_jax.running.atomic import write_json, write_text
from efn_jax.running.runs import read_run_config
from efn_jax.running.train_loop import position

CONFIG, METRICS, EVAL, POLICY, CHECKPOINTS = "config.json", "metrics.jsonl", "eval.json", "policy", "checkpoints"
BANK = "bank"  # the offline bank, unless the run keeps it elsewhere (efn_jax.running.offline.default_dir)


# ----------------------------------------------------------------------------------------------- writes
def check_writable(path: str) -> None:
    """Creates ``path`` (and its parents) and refuses, in one line, a directory this process cannot write."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as e:
        raise UsageError(f"run directory {path!r} is not writable: {e.strerror}") from None


# ----------------------------------------------------------------------------------------------- what is there
@dataclasses.dataclass(frozen=True)
class Found:
    """What a run directory holds: ``saved``, its config.json (None: none); ``checkpoint``, its latest checkpoint
    step (None: none); ``rows``, its metrics rows; ``finished``, an exported policy; ``entries``, its files;
    ``bank``, a saved offline bank in its bank/."""

    path: str
    entries: tuple[str, ...] = ()  # its files and directories, not those named with a leading dot
    saved: dict | None = None
    checkpoint: int | None = None
    rows: tuple[dict, ...] = ()
    finished: bool = False
    bank: bool = False

    @property
    def bank_alone(self) -> bool:
        """Its bank/ and nothing else: what a run stopped before it wrote its config.json leaves (stopped while it
        measured its bank, or the moment its collection was saved)."""
        return self.saved is None and self.entries == (BANK,) and self.bank


def inspect(run_dir: str) -> Found:
    """Reads what ``run_dir`` holds (nothing is written; a missing directory is an empty one)."""
    if not os.path.isdir(run_dir):
        if os.path.exists(run_dir):
            raise UsageError(f"run directory {run_dir!r} is a file, not a directory; pass another --run_dir")
        return Found(run_dir)
    entries = tuple(sorted(e for e in os.listdir(run_dir) if not e.startswith(".")))  # not temporaries
    saved = read_run_config(run_dir) if CONFIG in entries else None
    try:
        step = checkpoint.latest_step(os.path.join(run_dir, CHECKPOINTS))
    except Exception as e:  # noqa: BLE001 - orbax's own errors on a damaged directory
        raise UsageError(f"the checkpoints in {os.path.join(run_dir, CHECKPOINTS)!r} cannot be listed "
                         f"({_first_line(e)})") from None
    return Found(run_dir, entries, saved, step, tuple(read_metrics(os.path.join(run_dir, METRICS))),
                 os.path.isfile(os.path.join(run_dir, POLICY, "config.json")),
                 os.path.isfile(os.path.join(run_dir, BANK, bank_io.META_FILE)))


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def check_start(found: Found, resume: bool) -> None:
    """Refuses, in one line saying what to pass, a run that would overwrite or contradict what ``found`` holds: without
    ``resume``, a directory holding other files, a finished or checkpointed run, or logged epochs; with ``resume``, one
    without a run (``check_checkpoint`` then refuses one without a checkpoint). Starting over is allowed where a run
    left nothing of its training: its bank alone (stopped before it wrote config.json; the bank is reused where it is
    this run's, ``efn_jax.running.offline.check``), or config.json beside it (stopped before its first epoch)."""
    path = found.path
    if resume:
        if found.saved is None:
            raise UsageError(f"resume: nothing to resume in {path!r} (no config.json); start the run without "
                             "--resume")
        return
    if found.saved is None and found.entries and not found.bank_alone:
        raise UsageError(f"run directory {path!r} is not empty and holds no train.py run (no config.json); pass a "
                         "new or empty --run_dir")
    if found.finished:
        raise UsageError(f"run directory {path!r} holds a finished run (its policy/ is exported); pass --resume "
                         "with a larger --total_steps to train it further, or a new --run_dir")
    if found.checkpoint is not None:
        raise UsageError(f"run directory {path!r} holds an unfinished run (checkpoint {found.checkpoint}); pass "
                         "--resume to continue it, or a new --run_dir")
    logged = [r for r in found.rows if not r.get("partial")]  # a partial row means nothing without its checkpoint
    if logged:
        raise UsageError(f"run directory {path!r} holds {len(logged)} logged epochs but no checkpoint to resume "
                         "them from; pass a new --run_dir, or remove its metrics.jsonl to start over there")


def check_checkpoint(found: Found) -> None:
    """A resumed run needs a checkpoint; refused in one line where there is none."""
    if found.checkpoint is None:
        rows = [r for r in found.rows if not r.get("partial")]
        logged = f" (its {len(rows)} logged epochs were never checkpointed)" if rows else ""
        raise UsageError(f"resume: the run in {found.path!r} saved no checkpoint to resume from{logged}; start it "
                         "over without --resume" + (" in a new --run_dir" if rows else ""))


# ----------------------------------------------------------------------------------------------- metrics.jsonl
def read_metrics(path: str) -> list[dict]:
    """The rows of a metrics.jsonl (none where it is missing). A last line cut short (a run killed while a row was
    appended by an older version) is dropped; any other line that is not a JSON object is refused."""
    try:
        with open(path) as f:
            lines = f.read().split("\n")
    except FileNotFoundError:
        return []
    except (OSError, UnicodeDecodeError) as e:
        raise UsageError(f"{path!r} cannot be read ({e}); move it away to start its log afresh") from None
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            row = None
        if not isinstance(row, dict):
            if i == len(lines) - 1:  # no final newline: a torn last row
                break
            raise UsageError(f"{path!r} line {i + 1} is not a JSON object; repair or move the file away")
        rows.append(row)
    return rows


def rows_to_resume(rows, env_steps: int) -> tuple[list[dict], dict | None]:
    """(the finished epochs' rows a run resumed at ``env_steps`` keeps, the partial row of the epoch it resumes in,
    or None): rows logged after that point are dropped (they are trained again)."""
    kept = [r for r in rows if not r.get("partial") and int(r.get("env_steps", 0)) <= env_steps]
    partial = next((r for r in reversed(rows) if r.get("partial") and int(r.get("env_steps", -1)) == env_steps),
                   None)
    return kept, partial


class MetricsLog:
    """metrics.jsonl, rewritten whole and renamed into place at every row (``enabled`` False: nothing is written,
    the processes other than 0 of a multi-host run). A partial row is replaced by the next row."""

    def __init__(self, path: str, rows=(), enabled: bool = True):
        self.path, self.rows, self.enabled = path, list(rows), enabled

    def add(self, row: dict) -> None:
        if self.rows and self.rows[-1].get("partial"):
            self.rows.pop()
        self.rows.append(row)
        self.write()

    def write(self) -> None:
        if self.enabled:
            write_text(self.path, "".join(json.dumps(r) + "\n" for r in self.rows))


# ----------------------------------------------------------------------------------------------- resuming
RESUME_MAY_CHANGE = ("total_steps", "bank_placement", "bank_replicate_fraction")  # length and bank placement


def check_resumable(saved: dict, config, identity: dict, run_dir: str) -> None:
    """A resumed run must match the saved one (``saved``: its config.json) in everything but its length
    (``total_steps``) and where its bank lives (fields added since the run was saved take their defaults); the
    refusal names the fields that differ."""
    from efn_jax import config as config_lib

    saved_groups = saved["config"].get("train", {}).get("groups", 1)
    if saved_groups != config.train.groups:
        raise UsageError(f"resume: the run in {run_dir!r} trained {saved_groups} data-parallel group(s); use "
                         f"{saved_groups} groups (on any number of devices that divides it)")
    try:
        old = _comparable(config_lib.to_dict(config_lib.from_dict(saved["config"])))
    except (TypeError, ValueError) as e:
        raise UsageError(f"resume: the saved config.json cannot be read ({e})") from None
    trained_on = {k: saved.get(k) for k in identity}
    if trained_on != identity:
        raise UsageError(f"resume: the run in {run_dir!r} was trained on {trained_on}, not {identity}")
    new = _comparable(config_lib.to_dict(config))
    differ = [f"{section}.{k}".rstrip(".") for section in sorted(set(old) | set(new))
              for k in sorted(set(_fields(old, section)) | set(_fields(new, section)))
              if _fields(old, section).get(k) != _fields(new, section).get(k)]
    if differ:
        shown = ", ".join(f"{d} {_get(old, d)!r} -> {_get(new, d)!r}" for d in differ[:4])
        raise UsageError(f"resume: the config differs from the run saved in {run_dir!r} ({shown}); pass the same "
                         "flags (only the total steps may grow)")


def _comparable(c: dict) -> dict:
    """A config dict without what a resumed run may change, its length and its bank placement, nor what it derives
    again when it starts (``config.DERIVED``: the residual's latent scale, from its bound)."""
    derived = {tuple(name.split(".")) for name in config_lib.DERIVED}
    c = {section: {k: v for k, v in fields.items() if (section, k) not in derived} if isinstance(fields, dict)
         else fields for section, fields in c.items()}
    return {**c, "train": {k: v for k, v in c["train"].items() if k not in RESUME_MAY_CHANGE}}


def _fields(c: dict, section: str) -> dict:
    value = c.get(section)
    return value if isinstance(value, dict) else {"": value}


def _get(c: dict, dotted: str):
    section, _, key = dotted.partition(".")
    return _fields(c, section).get(key)


# ----------------------------------------------------------------------------------------------- the grown bank
GROWN_BANK = "grown_bank"  # the training bank grown with the policy's successes (bank.grow), saved with checkpoints
GROWN_STAMP = "checkpoint.json"  # in it: {"step": the checkpoint it was saved with}


def save_grown_bank(bank, run_dir: str, step: int) -> None:
    """The grown bank, stamped with the checkpoint ``step`` it belongs to (saved after that checkpoint: a run killed
    between the two resumes from the checkpoint the saved bank belongs to)."""
    bank_io.save(bank, os.path.join(run_dir, GROWN_BANK), extra={GROWN_STAMP: dict(step=int(step))})


def grown_bank(run_dir: str, latest: int, steps) -> tuple[int, object | None]:
    """(the checkpoint step a run with a growing bank resumes from, its grown bank or None): the step the saved bank
    is stamped with (the latest, unless a run was killed between a checkpoint and its bank), or the latest for a
    bank saved without a stamp; None where no bank was saved (the offline bank then serves). Refuses, in one line,
    a bank whose checkpoint is no longer kept, or that cannot be read."""
    directory = os.path.join(run_dir, GROWN_BANK)
    if not os.path.exists(os.path.join(directory, bank_io.META_FILE)):
        return latest, None
    stamp_file = os.path.join(directory, GROWN_STAMP)
    try:
        with open(stamp_file) as f:
            stamp = int(json.load(f)["step"])
    except FileNotFoundError:
        stamp = latest
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise UsageError(f"resume: {stamp_file!r} cannot be read ({e}); restore it or start the run over") from None
    if stamp not in steps:
        raise UsageError(f"resume: the grown bank in {directory!r} belongs to checkpoint {stamp}, which is not kept "
                         f"(kept: {list(steps)}); start the run over")
    try:
        return stamp, bank_io.load(directory)
    except bank_io.BankFormatError as e:
        raise UsageError(f"resume: the grown bank in {directory!r} cannot be used: {e}") from None


# ----------------------------------------------------------------------------------------------- config and resume
def write_config(config, spec, run_dir: str, record: dict) -> None:
    """config.json: the spec's identity, the config as the run trains it (with what it measured on its bank), the
    command and the device (atomically), written once per run."""
    write_json(os.path.join(run_dir, CONFIG), dict(spec.identity, config=config_lib.to_dict(config), **record))


def resume(config, run_dir: str, carry, train_bank, main: bool, log=print):
    """(carry, training bank, metrics rows kept, the partial row of the epoch resumed in) from the latest checkpoint
    (for a growing bank, the checkpoint its saved bank belongs to); metrics.jsonl is rewritten to the rows kept."""
    ckpt_dir = os.path.abspath(os.path.join(run_dir, CHECKPOINTS))
    step, grown = checkpoint.latest_step(ckpt_dir), None
    if config.bank.grow:
        step, grown = grown_bank(run_dir, step, checkpoint.all_steps(ckpt_dir))
    carry = checkpoint.restore_checkpoint(ckpt_dir, carry, step)
    if grown is not None:
        train_bank = grown
        log(f"resumed the grown bank ({int(bank_lib.num_rollouts(train_bank))} rollouts)")
    env_steps = int(carry.train.env_steps)
    rows, partial = rows_to_resume(read_metrics(os.path.join(run_dir, METRICS)), env_steps)
    MetricsLog(os.path.join(run_dir, METRICS), rows + ([partial] if partial else []), main).write()
    epoch, into = position(env_steps, config.train.num_envs, config.train.steps_per_epoch)
    log(f"resumed from epoch {epoch}" + (f" and {into} steps into epoch {epoch + 1}" if into else "")
        + f" ({env_steps} env steps)")
    return carry, train_bank, rows, partial
