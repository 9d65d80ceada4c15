"""Usage errors (unknown option, unknown command, missing argument) exit 2 with click's message."""

import pytest

from tmscal.cli.main import run


@pytest.mark.parametrize(
    "argv, text",
    [
        (["identify", "--bogus"], "No such option: --bogus"),
        (["nocmd"], "No such command 'nocmd'"),
        (["identify"], "Missing argument"),
        (["datasets", "make", "bev", "--cases", "0"], "--cases"),
    ],
)
def test_usage_errors_exit_2(argv, text, capsys):
    assert run(argv) == 2
    assert text in capsys.readouterr().err
