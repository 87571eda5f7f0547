"""The one command-line entry: ``dclpose <command>`` dispatches to each module's main(argv)."""

import subprocess
import sys

import pytest

from dclpose import cli


def test_help_lists_every_command(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    for name in [*cli.COMMANDS, "bench"]:
        assert f"  {name} " in out


def test_no_command_and_an_unknown_command_are_usage_errors(capsys):
    assert cli.main([]) == 2
    assert cli.main(["no-such-command"]) == 2
    assert "unknown command 'no-such-command'" in capsys.readouterr().err


def test_each_command_is_its_modules_main(monkeypatch):
    seen = {}
    import importlib

    for name, (module, _) in cli.COMMANDS.items():
        mod = importlib.import_module(module)
        monkeypatch.setattr(mod, "main", lambda argv, _n=name: seen.setdefault(_n, argv) and 0)
        assert cli.main([name, "--flag", "x"]) == 0
    assert seen == {name: ["--flag", "x"] for name in cli.COMMANDS}


def test_a_missing_extra_is_a_message_but_a_broken_import_is_a_traceback(monkeypatch, capsys):
    import importlib

    def fake_import(name):
        raise ModuleNotFoundError(f"No module named '{missing}'", name=missing)

    monkeypatch.setattr(importlib, "import_module", fake_import)
    missing = "torch"
    assert cli.main(["train"]) == 2 and "needs torch, which is not installed" in capsys.readouterr().err
    missing = "dclpose.model.no_such_module"
    with pytest.raises(ModuleNotFoundError):
        cli.main(["train"])


def test_bench_lists_and_runs_the_scripts():
    out = subprocess.run([sys.executable, "-m", "dclpose", "bench"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "accuracy_splits" in out.stdout and "slow_clients" in out.stdout
    out = subprocess.run(
        [sys.executable, "-m", "dclpose", "bench", "icp_bench", "--help"], capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0 and "usage" in out.stdout
    out = subprocess.run([sys.executable, "-m", "dclpose", "bench", "nope"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "no benchmark 'nope'" in out.stderr
