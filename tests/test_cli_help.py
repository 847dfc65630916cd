"""Every option and argument of every ``fgo-*`` command says what it does in ``--help``."""

from __future__ import annotations

import argparse
import importlib

import pytest

# command -> (module, parser factory); the factories build the parsers the entry points use
PARSERS = {
    "fgo-convert": ("gnss_io.cli", "build_convert_parser"),
    "fgo-spp": ("gnss_io.cli", "build_spp_parser"),
    "fgo-sim": ("gnss_io.sim.cli", "build_parser"),
    "fgo-run": ("evaluation.run_cli", "build_parser"),
    "fgo-train": ("gate.cli", "build_train_parser"),
    "fgo-eval": ("gate.cli", "build_eval_parser"),
    "fgo-compare": ("evaluation.cli", "build_compare_parser"),
    "fgo-report": ("evaluation.cli", "build_report_parser"),
    "fgo-export": ("evaluation.export_cli", "build_parser"),
    "fgo-label": ("epochs.cli", "build_parser"),
}


def _undocumented(parser: argparse.ArgumentParser, where: str) -> list[str]:
    missing = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                missing += _undocumented(sub, f"{where} {name}")
        elif not action.help:
            missing.append(f"{where} {'/'.join(action.option_strings) or action.dest}")
    return missing


@pytest.mark.parametrize("command", sorted(PARSERS))
def test_every_option_has_help_text(command: str) -> None:
    module, factory = PARSERS[command]
    parser = getattr(importlib.import_module(module), factory)()
    assert _undocumented(parser, command) == []


def test_fgo_run_and_fgo_compare_share_the_smoother_defaults() -> None:
    # Issue 13: the two commands gave different numbers for the same gate and log because their
    # --update-every defaults differed; they now share one definition.
    run = getattr(importlib.import_module("evaluation.run_cli"), "build_parser")()
    compare = getattr(importlib.import_module("evaluation.cli"), "build_compare_parser")()
    compare_defaults = {a.dest: a.default for a in compare._actions}
    shared = [a for a in run._actions if a.dest in compare_defaults and a.dest not in ("help", "log", "out", "save",
                                                                                         "force", "verbose", "debug",
                                                                                         "gate_arg", "model")]
    assert {a.dest for a in shared} >= {"lag", "solver", "update_every", "robust", "weighting", "pr_sigma", "static"}
    assert {a.dest: a.default for a in shared} == {a.dest: compare_defaults[a.dest] for a in shared}


@pytest.mark.parametrize("dest, enum_path", [("solver", "fgo.config:SolverKind"), ("robust", "fgo.noise:RobustKernel"),
                                             ("weighting", "fgo.noise:Weighting")])
def test_smoother_option_choices_are_the_config_enums(dest: str, enum_path: str) -> None:
    # The parser spells the choices out (--help must not load GTSAM); fgo.cli.smoother_config
    # turns each into its enum, so the two lists must be the same, in the enum's order.
    module, name = enum_path.split(":")
    enum = getattr(importlib.import_module(module), name)
    parser = argparse.ArgumentParser()
    importlib.import_module("fgo.cli").add_smoother_options(parser)
    action = next(a for a in parser._actions if a.dest == dest)
    assert list(action.choices) == [k.value for k in enum]
