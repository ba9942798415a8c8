"""The CLI's contract for bad input, shared by the CLI tests: exit status 2 and one line, no traceback."""

import pytest

from equibot.cli import main


def cli_error(capsys, argv) -> str:
    """The one-line error that ``equibot <argv>`` prints (exit status 2, no traceback)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err
