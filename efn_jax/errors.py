"""The one error type the pipeline raises for a problem the user can fix (bad input, a missing or mismatched run
directory, checkpoint or bank). Its message is one line; ``train.py`` and ``eval.py`` print it without a
traceback and exit with status 2."""
from __future__ import annotations


class UsageError(ValueError):
    """A problem with the user's input, a run directory, a checkpoint or a bank, said in one line."""


def check_fields(section: str, config, rules) -> None:
    """Raises ``ValueError("<section>.<field> must be <want>, got <value>")``, one line, for the first of ``rules``
    ((field, ok, want) triples) whose value ``ok`` rejects or cannot judge (None or a string where a number
    belongs)."""
    for name, ok, want in rules:
        value = getattr(config, name)
        try:
            good = bool(ok(value))
        except (TypeError, ValueError, OverflowError):
            good = False
        if not good:
            raise ValueError(f"{section}.{name} must be {want}, got {value!r}")
