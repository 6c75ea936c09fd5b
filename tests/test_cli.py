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



def test_every_config_tool_reads_set_the_same_way():
    import argparse

    from wspct3d_tf.cli.common import config_overrides
    from wspct3d_tf.errors import ConfigError

    parsers = {m: importlib.import_module(f"wspct3d_tf.cli.{m}").build_parser()
               for m in sorted(set(SUBCOMMANDS.values()))}
    tools = {m: p for m, p in parsers.items() if "--set" in p._option_string_actions}
    assert {"demo", "detect", "prepare_data", "train_student", "train_teacher", "train_uvpm"} <= set(tools)
    for module, parser in tools.items():
        action = parser._option_string_actions["--set"]
        assert (action.dest, action.default, action.metavar) == ("overrides", [], "KEY=VALUE"), module
        ns = argparse.Namespace(overrides=[])
        for text in ("student.crop_size=64", "eval.iou_thresholds=[0.5]"):
            action(parser, ns, text)  # what argparse does for each --set on the command line
        assert config_overrides(ns) == {"student.crop_size": 64, "eval.iou_thresholds": [0.5]}, module
    with pytest.raises(ConfigError, match="key.sub=value"):
        config_overrides(argparse.Namespace(overrides=["nonsense"]))
