"""What ``train.py`` and ``eval.py`` share: an argparse parser that refuses a bad flag in one line, a help formatter,
and flags derived from the fields of a frozen dataclass (a config section, ``evaluation.EvalSettings``), so that a
flag's type, default and choices come from the library and cannot drift from it."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Iterable, Mapping, Sequence

from efn_jax.errors import UsageError
from efn_jax.running.interrupts import EXIT_STATUS

# --site_demos N of both command lines: the bank starts from the spec's site demonstrations instead of base-policy
# rollouts, N per task at the most-demonstrated site (efn_jax.memory.demos); unset, it starts from no demonstration
SITE_DEMOS_HELP = ("the bank starts from site demonstrations instead of base-policy rollouts, N per task at the "
                   "most-demonstrated site")


class Parser(argparse.ArgumentParser):
    """argparse, but a bad flag is refused in one line (``<prog>: error: ...``, status 2) instead of the usage
    text followed by the error: ``--help`` shows the usage."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's help with each flag's default, except a None one: the help of a flag that is unset by default
    says what it then leaves (``field_flag``'s ``unset``)."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def _boolean(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0"):
        raise argparse.ArgumentTypeError(f"takes true or false, got {text!r}")
    return text.lower() in ("true", "1")


def field_flag(parser, defaults, field: str, what: str, *, flag: str | None = None,
               choices: Sequence | None = None, unset: str | None = None) -> None:
    """Adds ``--<flag>`` (``--<field>`` by default) to ``parser`` (or an argument group) for the field ``field`` of
    the frozen dataclass instance ``defaults``, typed as its value there (a bool takes true or false). Its default
    is that value; with ``unset`` it is None, which leaves the field to whatever else sets it (``unset`` says what,
    in the help: "the preset's")."""
    value = getattr(defaults, field)
    if value is None:
        raise TypeError(f"{type(defaults).__name__}.{field} defaults to None: its flag's type cannot be derived")
    kind = _boolean if isinstance(value, bool) else type(value)
    default, shown = (None, unset) if unset is not None else (value, "%(default)s")
    parser.add_argument(f"--{flag or field}", type=kind, default=default, choices=choices,
                        help=f"{what} (default: {shown})")


def field_flags(parser, defaults, fields: Iterable[tuple[str, str]], choices: Mapping[str, Sequence] | None = None,
                unset: str | None = None) -> None:
    """``field_flag`` for each ``(field, what it is)`` of ``fields``, with the choices ``choices`` names for it."""
    for field, what in fields:
        field_flag(parser, defaults, field, what, choices=(choices or {}).get(field), unset=unset)


# XLA on GPU records whole while loops and conditionals (a training epoch's lax.scan) as command buffers, so the
# runtime launches each iteration's kernels as one graph instead of one by one. Opt-in (bench/results/README.md,
# "Measurements behind the code's defaults").
COMMAND_BUFFER_FLAG = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"


def with_command_buffers(xla_flags: str | None) -> str:
    """``XLA_FLAGS`` with while/conditional command buffers on (unchanged where they already name command buffers)."""
    flags = (xla_flags or "").strip()
    if "--xla_gpu_enable_command_buffer" in flags:
        return flags
    return f"{flags} {COMMAND_BUFFER_FLAG}".strip()


def main(prog: str, parse_args: Callable, check: Callable, run: Callable, argv=None) -> int:
    """A CLI's whole life: parse ``argv`` (the process's by default), ``check(args)`` every value before any work, then
    ``run(args, argv)``; a ``UsageError`` from either is one line, ``<prog>: error: ...``, and status 2; a Ctrl-C that
    reaches it (before a run installs its own handling, ``efn_jax.running.interrupts``) is one line and status 130."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parse_args(argv)
        check(args)
        return run(args, argv)
    except UsageError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\n{prog}: interrupted", file=sys.stderr)
        return EXIT_STATUS
