"""What a person at a terminal gets: log levels, progress bars, and output a closed pipe does not break.

Every command logs through the ``logging`` module under ``spikeloop.<name>``
(``-q``: warnings and errors only, ``-v``: debug as well) and initialises
Zenoh's own log from ``RUST_LOG`` or the same level.  Progress bars are drawn
only on a terminal: a pipe or a log file gets no bar.  When the reader of
stdout goes away (``spikeloop run ... | head``), the rest of the output is
dropped and the command carries on to its end.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys

ROOT = "spikeloop"
_LEVELS = {-1: logging.WARNING, 0: logging.INFO, 1: logging.DEBUG}
_ZENOH_LEVELS = {-1: "error", 0: "error", 1: "info"}


class _Stderr(logging.Handler):
    """Writes to whatever sys.stderr is at the time (tests swap it), one flushed line per record."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            sys.stderr.write(self.format(record) + "\n")  # one write: threads of a node log at once
            sys.stderr.flush()
        except (BrokenPipeError, ValueError):  # stderr closed: nowhere left to say it
            pass


def add_verbosity(parser: argparse.ArgumentParser) -> None:
    g = parser.add_mutually_exclusive_group()
    g.add_argument("-v", "--verbose", dest="verbosity", action="store_const", const=1, default=0,
                   help="log more (debug lines, Zenoh's info)")
    g.add_argument("-q", "--quiet", dest="verbosity", action="store_const", const=-1, help="log warnings and errors only")


def verbosity_args(verbosity: int) -> list[str]:
    """The flag that gives a child process the same verbosity."""
    return {1: ["-v"], -1: ["-q"]}.get(verbosity, [])


def setup(verbosity: int = 0, zenoh_log: bool = True) -> None:
    """Route spikeloop's loggers to stderr at the level `verbosity` asks for (-1, 0 or 1)."""
    logger = logging.getLogger(ROOT)
    logger.handlers[:] = [_Stderr()]
    logger.handlers[0].setFormatter(logging.Formatter("%(message)s"))
    logger.setLevel(_LEVELS[max(-1, min(1, verbosity))])
    logger.propagate = False
    if zenoh_log:
        import zenoh

        # Zenoh's log lines (on stdout) are coloured unless NO_COLOR is set: escape codes in a log file or
        # in `spikeloop run`'s relayed output are noise
        if not _isatty(sys.stdout):
            os.environ.setdefault("NO_COLOR", "1")
        zenoh.init_log_from_env_or(_ZENOH_LEVELS[max(-1, min(1, verbosity))])


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def logger(name: str) -> logging.Logger:
    base = logging.getLogger(ROOT)
    if not base.handlers:  # used without a command (in-process, tests): as a command at the default level would
        setup(0, zenoh_log=False)
    return logging.getLogger(f"{ROOT}.{name}")


def level_of(msg: str) -> int:
    """A node's one-line messages say what they are: "error: ...", "warning: ..."."""
    if msg.startswith("error:"):
        return logging.ERROR
    if msg.startswith("warning:"):
        return logging.WARNING
    return logging.INFO


def progress(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it"):
    """A tqdm bar on stderr when it is a terminal and the level allows it; else the iterable unchanged."""
    from tqdm import tqdm

    quiet = logging.getLogger(ROOT).getEffectiveLevel() > logging.INFO
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, leave=True,
                disable=quiet or not sys.stderr.isatty(), dynamic_ncols=True)


def err(text: str) -> None:
    """A line on stderr that does not tear a progress bar drawn there."""
    from tqdm import tqdm

    try:
        tqdm.write(text, file=sys.stderr)
    except (BrokenPipeError, ValueError):
        pass


class _ClosedPipeSafe:
    """sys.stdout that, once its reader has gone, drops the rest instead of raising BrokenPipeError."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        try:
            return self._stream.write(text)
        except BrokenPipeError:
            self._drop()
            return len(text)

    def flush(self) -> None:
        try:
            self._stream.flush()
        except BrokenPipeError:
            self._drop()

    def _drop(self) -> None:
        # Point the file descriptor at /dev/null so that the interpreter's own
        # flush at exit does not raise either.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, self._stream.fileno())
            os.close(devnull)
        except (OSError, ValueError):
            pass

    def __getattr__(self, name):
        return getattr(self._stream, name)


def survive_closed_pipe() -> None:
    # stderr too: `cmd 2>&1 | head` closes both, and a launcher that died on its
    # next error line would leave its nodes running
    if not isinstance(sys.stdout, _ClosedPipeSafe):
        sys.stdout = _ClosedPipeSafe(sys.stdout)
    if not isinstance(sys.stderr, _ClosedPipeSafe):
        sys.stderr = _ClosedPipeSafe(sys.stderr)
