"""What the command lines share: refusals in one line, argument types, and Warp's start-up.

A refused command line ends with one line on stderr that names the problem and exit status 2,
whichever check refused it: argparse's own (``Parser``), a type below, or a CLI's checks before it
builds anything (``symdex.preflight``).
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import tempfile
from pathlib import Path


class Parser(argparse.ArgumentParser):
    """argparse, refusing in one line: its usage block above the error would make a refusal a
    screenful; ``--help`` still prints it."""

    def error(self, message: str):
        self.exit(2, f"error: {message} (--help lists the options)\n")


def positive_int(text: str) -> int:
    value = int_argument(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def non_negative_int(text: str) -> int:
    value = int_argument(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value


def port(text: str) -> int:
    """A TCP port, or 0 for a free one: viser, given a port past 65535, tries the next one forever."""
    value = int_argument(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port is 0 (any free one) to 65535, got {value}")
    return value


def int_argument(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None


NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def quiet_warp() -> None:
    """Warp initialised without its banner and build lines (a run prints its own progress) and
    without the warning its native library writes to stderr on a machine without a GPU driver:
    every CPU run would start with it, and a CLI that is asked for a GPU says itself that there is
    none. Anything else Warp writes while it starts still reaches stderr."""
    import warp as wp

    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        written = captured.read().decode(errors="replace")
    sys.stderr.write("".join(line for line in written.splitlines(keepends=True) if NO_DRIVER not in line))
    sys.stderr.flush()


COMPILED = re.compile(r"took ([0-9.]+) ms +\(compiled\)")


class KernelBuildTimer:
    """Seconds Warp spends compiling kernel modules (not loading them from its cache) while this is
    its logger: a first run on an empty cache spends minutes on it, once per Warp version, which
    a run's timings should not pass off as training. Warp times every module load and reports it
    at its info level; the reports of builds are summed, other info is dropped, warnings and
    errors go to the logger this replaces."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def __enter__(self) -> KernelBuildTimer:
        import warp as wp

        self._level, self._previous = wp.config.log_level, wp.get_logger()
        wp.config.log_level = wp.LOG_INFO
        wp.set_logger(self)
        return self

    def __exit__(self, *exc) -> None:
        import warp as wp

        wp.set_logger(self._previous)
        wp.config.log_level = self._level

    def debug(self, message: str) -> None:
        pass

    def info(self, message: str) -> None:
        found = COMPILED.search(message)
        if found:
            self.seconds += float(found[1]) / 1e3

    def warning(self, message: str, category=None, stacklevel: int = 1) -> None:
        self._previous.warning(message, category, stacklevel + 1)

    def error(self, message: str) -> None:
        self._previous.error(message)


def kernel_cache() -> Path:
    import warp as wp

    return Path(wp.config.kernel_cache_dir)
