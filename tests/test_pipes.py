"""Every command's output stays readable in a pipe (issue 13): run as a user would run it, with
stdout and stderr piped and ``COLUMNS=80``, no line is wrapped (the output equals the output at
``COLUMNS=400`` line for line, up to the digits of timings) and no progress bar, spinner, carriage
return or terminal escape reaches the pipe. ``--help`` may wrap at 80 columns, but only between
words (the words are the same at both widths).

The commands run as processes of the installed console scripts on small inputs: a 10 s
simulated urban drive written by ``fgo-sim`` itself, and the real walk (UBX) and Berlin (RINEX)
recordings for ``fgo-convert``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent
#: progress-bar glyphs of tqdm ("█", eighth blocks, "NN%|") and rich ("╸", "╺"), braille spinners
BAR = re.compile(r"[█▏▎▍▌▋▊▉╸╺⠋⠙⠹⠸⠼⠴⠦⠧⠇⠏]|\d+%\|")
COMMANDS = ("fgo-convert", "fgo-spp", "fgo-sim", "fgo-run", "fgo-train", "fgo-eval", "fgo-compare",
            "fgo-report", "fgo-export", "fgo-label")


def _start(argv: list[str], cwd: Path, columns: int) -> subprocess.Popen:
    env = {**os.environ, "COLUMNS": str(columns), "LINES": "25", "TERM": "xterm-256color"}
    env.pop("FORCE_COLOR", None)
    return subprocess.Popen([str(BIN / argv[0]), *argv[1:]], cwd=cwd, env=env, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _result(p: subprocess.Popen) -> tuple[int, str]:
    out, err = p.communicate(timeout=600)
    return p.returncode, out.decode() + "\n--- stderr ---\n" + err.decode()


def _run(argv: list[str], cwd: Path, columns: int) -> tuple[int, str]:
    return _result(_start(argv, cwd, columns))


def _unreadable(text: str) -> list[str]:
    return [line for line in text.split("\n") if BAR.search(line) or "\r" in line or "\x1b" in line]


def _shape(text: str) -> list[str]:
    """Lines with every digit run as '#' (timings and rates change between two runs) and runs
    of spaces or table rules as one."""
    lines = (re.sub(r"\d+", "#", line).rstrip() for line in text.split("\n"))
    return [re.sub(r"([━─ ])\1+", r"\1", line) for line in lines]  # table widths follow the digits


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pipes")
    code, out = _run(["fgo-sim", "--preset", "urban", "--duration", "10", "--seed", "4", "-o", "sim.mcap",
                      "--force"], d, 80)
    assert code == 0, out
    return d


def _cases(shared: Path) -> dict[str, list[str]]:
    w, b = shared / "walk_0827", shared / "berlin_potsdamer_platz"
    return {
        "fgo-sim": ["fgo-sim", "--preset", "urban", "--duration", "10", "--seed", "4", "-o", "sim2.mcap", "--force"],
        "fgo-convert ubx": ["fgo-convert", "ubx", str(w / "gnss_1730.ubx"), "-o", "walk.mcap", "--force"],
        "fgo-convert rinex": ["fgo-convert", "rinex", str(b / "Berlin_Potsdamer_Platz.obs"), str(b / "brdc1580.16n"),
                              str(b / "brdc1580.16g"), "-o", "berlin.mcap", "--force"],
        "fgo-spp": ["fgo-spp", "sim.mcap", "--out", "spp", "--force"],
        "fgo-run": ["fgo-run", "--gate", "raim", "sim.mcap", "--out", "run", "--save", "run.rrd", "--force"],
        "fgo-export": ["fgo-export", "spp", "--out", "exp", "--force"],
        "fgo-compare": ["fgo-compare", "sim.mcap", "--gates", "passthrough,raim", "--out", "cmp", "--jobs", "1",
                        "--force"],
        "fgo-label": ["fgo-label", "sim.mcap", "-o", "labelled.mcap", "--replace-labels", "--force"],
        "fgo-train": ["fgo-train", "--model", "svm", "sim.mcap", "-o", "svm.npz", "--no-cache", "--force"],
        "fgo-eval": ["fgo-eval", "--model", "svm", "sim.mcap", "--out", "eval", "--no-cache", "--force"],
    }


#: minutes of torch/GTSAM start-up and smoothing between them: the slow tier (-m slow)
SLOW = {"fgo-run", "fgo-compare", "fgo-train", "fgo-eval"}
CASES = [pytest.param(c, marks=pytest.mark.slow) if c in SLOW else c for c in _cases(Path("."))]


@pytest.mark.parametrize("case", CASES)
def test_output_in_a_pipe_is_unwrapped_and_has_no_bars(case, work, shared_data):
    argv = _cases(shared_data)[case]
    if case == "fgo-export":  # needs the run's folder
        assert _run(_cases(shared_data)["fgo-run"], work, 80)[0] == 0
    # both widths at once, into two folders (the same relative paths, so the same messages)
    wide = work / "wide"
    if not wide.is_dir():
        wide.mkdir()
        for f in work.glob("*.mcap"):
            (wide / f.name).symlink_to(f)
    for d in (work, wide):
        if case == "fgo-export" and not (d / "spp").is_dir():  # needs a run's folder
            assert _run(_cases(shared_data)["fgo-spp"], d, 80)[0] == 0
    p80, p400 = _start(argv, work, 80), _start(argv, wide, 400)
    (code80, out80), (code400, out400) = _result(p80), _result(p400)
    assert code80 == 0, out80
    assert code400 == 0, out400
    assert not _unreadable(out80), _unreadable(out80)
    assert _shape(out80) == _shape(out400), f"{case}: output depends on the terminal width:\n{out80}"
    assert len(out80.strip().split("\n")) >= 2  # it said something (a result line)


def _parsers():
    """(name, parser) of every command and sub-command, from the builders the scripts use."""
    import importlib

    from test_cli_help import PARSERS  # tests/ is on sys.path (pytest prepend mode)

    for prog, (module, builder) in PARSERS.items():
        parser = getattr(importlib.import_module(module), builder)()
        yield prog, parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                yield from ((f"{prog} {k}", sub) for k, sub in action.choices.items())


@pytest.mark.parametrize("columns", [80, 60])
def test_help_wraps_only_between_words(columns, monkeypatch):
    # argparse sizes help from COLUMNS (shutil.get_terminal_size), as the scripts do in a pipe
    for prog, parser in _parsers():
        monkeypatch.setenv("COLUMNS", "400")
        wide = parser.format_help()
        monkeypatch.setenv("COLUMNS", str(columns))
        narrow = parser.format_help()
        assert narrow.split() == wide.split(), prog  # the same words: a wrap never cut one
        assert max(len(line) for line in wide.splitlines()) > columns, prog  # so it did wrap


@pytest.mark.parametrize("argv", [["fgo-convert", "ubx", "--help"], ["fgo-convert", "rinex", "--help"],
                                  ["fgo-sim", "--help"], ["fgo-run", "--help"], ["fgo-train", "--help"],
                                  ["fgo-eval", "--help"], ["fgo-compare", "--help"]])
def test_long_commands_have_no_progress(argv, tmp_path):
    assert "--no-progress" in _run(argv, tmp_path, 400)[1]
