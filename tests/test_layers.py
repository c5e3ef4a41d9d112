"""The layer contracts in pyproject.toml ([tool.importlinter]) hold: import-linter reads the package's real
import graph (the CLI on top, core types and io below the algorithms)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_layer_contracts_are_kept(monkeypatch, capsys):
    from importlinter.cli import lint_imports

    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(str(ROOT / "src"))
    rc = lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True)
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "3 kept, 0 broken" in out
