"""docs/cell.md cannot rot: its blocks marked ``<!-- cell: run -->`` run here as written, in order,
in one namespace (the Python blocks share their names, as in one session), the ``loop``
commands in this process."""

from __future__ import annotations

import re
import shlex

from tests import ROOT

DOC = ROOT / "docs" / "cell.md"


def blocks() -> list[tuple[str, str]]:
    return re.findall(r"<!-- cell: run -->\n```(\w+)\n(.*?)```", DOC.read_text(), flags=re.S)


def test_cell_md_runs_as_written(tmp_path, monkeypatch, capsys):
    from loop_core.cli import main

    monkeypatch.chdir(tmp_path)
    steps = blocks()
    assert [lang for lang, _ in steps] == ["python", "bash", "python"], \
        "docs/cell.md's steps changed: update the test"
    namespace: dict = {}
    for lang, body in steps:
        if lang == "bash":
            for line in body.strip().splitlines():
                argv = shlex.split(line)
                assert argv[0] == "loop", line
                assert main(argv[1:] + ["progress=false"]) == 0, capsys.readouterr()
        else:
            exec(compile(body, str(DOC), "exec"), namespace)
    said = capsys.readouterr().out
    assert "12 views: reprojection error" in said and "table mm error:" in said
    assert (tmp_path / "calib" / "calibration.yaml").is_file()
