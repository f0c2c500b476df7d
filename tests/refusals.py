"""The one check of every CLI's table of bad input: refused in one line, exit status 2, nothing lost."""

from pathlib import Path

import pytest


def files_under(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder``, by its path relative to it, with its contents."""
    return {str(path.relative_to(folder)): path.read_bytes() for path in sorted(folder.rglob("*")) if path.is_file()}


def assert_each_refused(main, cases, capsys, kept: Path) -> None:
    """Each ``(argv, message)`` of ``cases`` ends ``main(argv)`` with exit status 2, no output but one
    line on stderr that holds ``message`` (no traceback: any other exception fails the test), and
    no file under ``kept`` made, changed or removed."""
    before = files_under(kept)
    for argv, message in cases:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        out, err = capsys.readouterr()
        assert (stop.value.code, out, len(err.splitlines())) == (2, "", 1) and message in err, (argv, out, err)
    assert files_under(kept) == before
