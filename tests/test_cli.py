"""Every `deviloc-jax` command has --help and is reachable from the console script."""
import subprocess
import sys

import pytest

from deviloc_jax.cli import COMMANDS, main


def test_top_level_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for name, _ in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", [n for n, _ in COMMANDS])
def test_each_command_has_help(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    assert "usage: deviloc-jax " + name in capsys.readouterr().out


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "deviloc_jax.cli", "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "crosscheck" in out.stdout


@pytest.mark.parametrize("argv,needle", [
    (["evaluate", "strecha", "--scene", "x", "--qt-size", "0"], "--qt-size: expected a finite number > 0"),
    (["evaluate", "strecha", "--scene", "x", "--image-size", "-5"], "--image-size: expected an integer >= 1"),
    (["evaluate", "strecha", "--scene", "x", "--n-matches", "0"], "--n-matches: expected an integer >= 1"),
    (["evaluate", "strecha", "--scene", "x", "--map-fraction", "1.5"], "--map-fraction: expected a number in (0, 1]"),
    (["evaluate", "strecha", "--scene", "x", "--ransac", "nan"], "--ransac: expected a finite number > 0"),
    (["evaluate", "strecha", "--scene", "x", "--shard", "3/2"], "--shard"),
    (["localize", "--map", "m", "--images", "i", "--queries", "q", "--out", "o", "--topk", "0"], "--topk"),
    (["localize", "--map", "m", "--images", "i", "--queries", "q", "--out", "o", "--conf-thr", "1"], "--conf-thr"),
    (["bench", "--runs", "0"], "--runs: expected an integer >= 1"),
    (["demo", "--topk", "0"], "--topk"),
])
def test_bad_numbers_are_usage_errors(argv, needle, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_expected_errors_print_one_line(tmp_path, capsys):
    from deviloc_jax.errors import DevilocError

    assert main(["evaluate", "strecha", "--scene", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("deviloc-jax: error: ") and "is not a Strecha scene" in err and len(err.splitlines()) == 1
    assert issubclass(__import__("deviloc_jax.maps", fromlist=["MapError"]).MapError, DevilocError)


def test_every_benchmark_resolves_and_the_small_ones_run():
    import importlib

    from deviloc_jax.cli import benches

    fns = {n: getattr(importlib.import_module(t.split(":")[0]), t.split(":")[1]) for n, t in benches().items()}
    assert all(callable(f) for f in fns.values())
    for name in ("pnp_2000", "lift_observed_5x8192", "cpa_3x2048"):
        rec = fns[name](runs=1)
        assert rec.name == name and rec.median_ms > 0


def test_every_help_states_each_default_once():
    """Each option of each command's --help names its default once: appended as "(default: X)"
    where the help says none itself and there is one (not for flags, nor "(default: None)"), and
    never appended to a help that already states it."""
    import argparse
    import re

    from deviloc_jax.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        text = parser.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text, name
        formatter = parser._get_formatter()
        for action in parser._actions:
            if not action.help or action.help == argparse.SUPPRESS:
                continue
            shown = formatter._expand_help(action)
            where = (name, action.option_strings, shown)
            if "default" in action.help:         # the help states it: nothing appended
                assert shown.count("(default:") == action.help.count("(default:"), where
            else:
                stated = action.default not in (None, False, argparse.SUPPRESS) and action.nargs != 0
                assert len(re.findall(r"\bdefault\b", shown)) == int(stated), where
    # the help of --query-images says its default itself, once
    localize = sub.choices["localize"]
    action = next(a for a in localize._actions if "--query-images" in a.option_strings)
    assert localize._get_formatter()._expand_help(action) == "folder of the query images (default: --images)"


def test_localize_names_missing_query_images_before_loading_anything(tmp_path, capsys):
    """A query image that is not there is named as missing, even when the pairs file does not list
    it either, and before the map (here an empty folder, no model) is read."""
    from deviloc_jax.datasets.evalset import queries_from_pairs, read_query_list

    (tmp_path / "images").mkdir()
    (tmp_path / "images" / "q1.jpg").write_bytes(b"x")
    (tmp_path / "map").mkdir()
    (tmp_path / "q.txt").write_text("q1.jpg PINHOLE 64 48 50 50 32 24\nq2.jpg PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "pairs.txt").write_text("q1.jpg r1.jpg\n")
    assert main(["localize", "--map", str(tmp_path / "map"), "--images", str(tmp_path / "images"), "--queries",
                 str(tmp_path / "q.txt"), "--pairs", str(tmp_path / "pairs.txt"), "--out", str(tmp_path / "r.txt"),
                 "--method", "baseline", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("deviloc-jax: error: 1 of 2 query images not found in") and "q2.jpg" in err
    assert "no pairs" not in err and len(err.splitlines()) == 1
    # the dataset loaders' path: a query without pairs and without an image is named as missing
    cams = read_query_list(tmp_path / "q.txt")
    with pytest.raises(ValueError, match=r"1 of 1 query images not found .*q2\.jpg"):
        queries_from_pairs(cams, {"q1.jpg": ["r1.jpg"]}, tmp_path / "images")
    with pytest.raises(ValueError, match=r"1 queries have no pairs, e.g. \['q1.jpg'\]"):
        queries_from_pairs(cams, {"q2.jpg": ["r1.jpg"]}, tmp_path / "images", names=["q1.jpg"])


def test_every_caller_reads_the_method_table(monkeypatch, capsys):
    """A lifting method added to `lifting.METHODS` alone reaches argparse (choices, help), the matcher
    checks, the LocalizeConfig and the assembly (its PIN, its second pass)."""
    import types

    from deviloc_jax import lifting
    from deviloc_jax.assembly import Parts, assemble, check_matcher, localize_config
    from deviloc_jax.cli import build_parser
    from deviloc_jax.datasets.evalset import Protocol
    from deviloc_jax.errors import UsageError
    from deviloc_jax.localize import LocalizeConfig

    monkeypatch.setitem(lifting.METHODS, "fake", lifting.MethodSpec("fake", "a stand-in", pin=True, subpixel=False))
    for command in ("localize", "evaluate"):
        with pytest.raises(SystemExit):
            main([command, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert "fake: a stand-in" in text and "never for baseline or sparse or fake" in text, command
    with pytest.raises(SystemExit):
        main(["map-density", "--help"])
    assert "fake" in capsys.readouterr().out
    assert build_parser().parse_args(["evaluate", "strecha", "--scene", ".", "--method", "fake"]).method == "fake"
    assert check_matcher("fake", None) == "xfeat"
    with pytest.raises(UsageError, match="--method fake runs PIN, and --matcher xfeat-lg has no features for it: "
                                         "use --method sparse, baseline or triangulation"):
        check_matcher("fake", "xfeat-lg")
    assert LocalizeConfig(method="fake").method == "fake"
    assert localize_config(Protocol(), "fake").subpixel is None and localize_config(Protocol(), "deviloc").subpixel
    pin = ({"p": 1}, "cfg")
    monkeypatch.setattr(Parts, "pin", lambda self, weights, matcher: pin)
    stub = types.SimpleNamespace(name="stub")
    pipe = assemble(Protocol(), "fake", stub, "the map", None)
    assert pipe.pin is pin and pipe.second is None and pipe.matcher is stub and pipe.smap == "the map"
    assert assemble(Protocol(), "baseline", stub, "the map", None).pin is None
    assert assemble(Protocol(), "deviloc", stub, "the map", None).second is not None
