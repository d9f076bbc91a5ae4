"""The ``hmarl`` command line: subcommands run and bad arguments give one-line errors."""

from __future__ import annotations

import json

import pytest

from hmarl_cbf.cli import main


def test_verify_install_reports_core_ok(capsys):
    assert main(["verify-install"]) == 0
    out = capsys.readouterr().out
    assert "core OK" in out and "qp solver" in out


def test_verify_install_reports_exactly_the_extras_pyproject_declares(capsys):
    """One row per optional-dependency group of pyproject.toml, none more (read from the file itself)."""
    import re
    import tomllib
    from pathlib import Path

    declared = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    main(["verify-install"])
    rows = re.findall(r"│ extra (\S+)", capsys.readouterr().out)
    assert rows == list(declared), (rows, list(declared))


def test_bench_qp_writes_json_and_markdown(tmp_path):
    js, md = tmp_path / "b.json", tmp_path / "b.md"
    assert main(["bench", "qp", "--quick", "--batches", "16", "--solvers", "hmarl", "--repeats", "1",
                 "--json", str(js), "--markdown", str(md)]) == 0
    records = json.loads(js.read_text())["records"]
    assert {r["mode"] for r in records} == {"fwd", "fwd_bwd"}
    assert all(r["solver"] == "hmarl" and r["max_err"] < 1e-6 for r in records)
    assert "| 16 | 2 | 8 |" in md.read_text()


def test_unknown_solver_is_a_clear_error(capsys):
    assert main(["bench", "qp", "--quick", "--solvers", "nope"]) == 2
    assert "unknown solvers" in capsys.readouterr().err


def test_unknown_subcommand_exits_with_usage():
    with pytest.raises(SystemExit):
        main(["frobnicate"])


def test_methods_mode_rejects_comparison_options(capsys):
    assert main(["bench", "qp", "--methods", "--solvers", "qpth"]) == 2
    assert "--methods" in capsys.readouterr().err
