"""Errors that are the user's to fix (bad input, unusable output folder): the CLI prints them without a traceback.

Exit statuses: one table for both command lines (``python -m generator`` and ``python -m trainer``). Every error
the project can name is one ``error: ...`` line on stderr and one of these codes; a traceback is a bug.

====  ====================  ========================================================================================
code  name                  meaning
====  ====================  ========================================================================================
0     ``EXIT_OK``           done
1     ``EXIT_INPUT``        a path or input that cannot be read or is invalid: a missing or corrupt dataset,
                            checkpoint, mesh / HDRI / texture folder, an output path that cannot be written, a
                            failed shard, ``verify`` problems
2     ``EXIT_USAGE``        a usage or config value that is not allowed (argparse's own code, out-of-range flags,
                            ``--set`` values outside their bounds, options that exclude each other)
3     ``EXIT_PROBLEMS``     ``verify --strict``: incomplete or missing shards (``--expect-shards``)
75    ``EXIT_TEMPFAIL``     retry later: a shard is held by another live worker (``render``, ``render-shard``)
124   ``EXIT_DEADLINE``     a deadline passed (as ``timeout(1)``)
130   ``EXIT_INTERRUPTED``  interrupted (Ctrl-C, SIGTERM): complete work is kept
====  ====================  ========================================================================================
"""

EXIT_OK = 0
EXIT_INPUT = 1
EXIT_USAGE = 2
EXIT_PROBLEMS = 3
EXIT_TEMPFAIL = 75  # sysexits.h EX_TEMPFAIL
EXIT_DEADLINE = 124  # timeout(1)
EXIT_INTERRUPTED = 130  # 128 + SIGINT

#: ``(code, name, meaning)`` of every exit status, for docs and tests.
EXIT_CODES: tuple[tuple[int, str, str], ...] = (
    (EXIT_OK, "EXIT_OK", "done"),
    (EXIT_INPUT, "EXIT_INPUT", "a path or input that cannot be read or is invalid (missing or corrupt dataset, "
     "checkpoint, asset folder; an output path that cannot be written; a failed shard; verify problems)"),
    (EXIT_USAGE, "EXIT_USAGE", "a usage or config value that is not allowed (bad flag, out-of-range value, "
     "options that exclude each other)"),
    (EXIT_PROBLEMS, "EXIT_PROBLEMS", "verify --strict: incomplete or missing shards"),
    (EXIT_TEMPFAIL, "EXIT_TEMPFAIL", "retry later: shards held by another live worker"),
    (EXIT_DEADLINE, "EXIT_DEADLINE", "a deadline passed"),
    (EXIT_INTERRUPTED, "EXIT_INTERRUPTED", "interrupted; complete work is kept"),
)


class UserError(RuntimeError):
    """Base class: the message says what is wrong and what to do."""


class UsageError(UserError):
    """A flag value that is not allowed (out of range, options that exclude each other): exit status 2."""


class InputError(UserError):
    """A mesh folder, HDRI folder, texture folder or config value cannot be used."""


class OutputError(UserError):
    """The output folder cannot be written (read-only, full disk, permissions). Complete shards are kept."""


def error_line(e: BaseException) -> str:
    """``error: <message>``: an exception's text (its type when it has none), as both CLIs print it."""
    text = str(e).strip() or type(e).__name__
    return f"error: {text}"


def stdout_closed() -> int:
    """What both command lines do when the reader of their standard output went away (``... | head``): stop
    writing, quietly (standard output pointed at ``/dev/null``, so that the interpreter's last flush cannot fail
    again), and exit ``EXIT_OK``: the command did what it was asked until nobody read it."""
    import os
    import sys

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError, AttributeError):  # no real stdout (captured in tests): nothing to redirect
        pass
    return EXIT_OK
