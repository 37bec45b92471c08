"""Assertions several test files share (``from helpers import ...``: pytest puts this folder on the path)."""

from cosim.cli import main


def usage_error(capsys, argv):
    """Run the CLI on ``argv``; assert exit 2, nothing on stdout and one ``eps-cosim: error:`` line; return it."""
    status = main([str(arg) for arg in argv])
    out, err = capsys.readouterr()
    assert status == 2, (argv, out, err)
    assert "Traceback" not in out + err
    assert out == "", (argv, out)
    lines = err.strip().splitlines()
    assert len(lines) == 1, (argv, err)
    assert lines[0].startswith("eps-cosim: error: "), lines[0]
    return lines[0]
