"""The one error type the pipeline raises for a problem the user can fix (bad input, a missing or mismatched run
directory, checkpoint or bank). Its message is one line; ``train.py`` and ``eval.py`` print it without a
traceback and exit with status 2."""
from __future__ import annotations


class UsageError(ValueError):
    """A problem with the user's input, a run directory, a checkpoint or a bank, said in one line."""
