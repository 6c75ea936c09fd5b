"""The `wspct3d` console script: every subcommand exists, tools/ wrap the same modules."""

import importlib
from pathlib import Path

import pytest

from wspct3d_tf.cli.main import SUBCOMMANDS, main

TOOLS = Path(__file__).resolve().parent.parent / "tools"


@pytest.mark.parametrize("module", sorted(set(SUBCOMMANDS.values())))
def test_every_subcommand_module_has_main(module):
    mod = importlib.import_module(f"wspct3d_tf.cli.{module}")
    assert callable(mod.main)
    assert (TOOLS / f"{module}.py").read_text().count(f'run_module("{module}"') == 1


def test_help_and_unknown_subcommand(capsys):
    assert main(["--help"]) == 0
    assert "evaluate" in capsys.readouterr().out
    assert main(["no-such-thing"]) == 2
    assert "unknown subcommand" in capsys.readouterr().err


def test_subcommand_help_exits_cleanly(capsys):
    with pytest.raises(SystemExit) as e:
        main(["evaluate", "--help"])
    assert e.value.code == 0
    assert "--label-dir" in capsys.readouterr().out
