"""Every `fsd` command and option explains itself: `fsd <command> -h` is where a user looks first."""

from __future__ import annotations

import argparse

from fsd_common.cli import build_parser


def _walk(parser: argparse.ArgumentParser, path: str):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                yield f"{path} {name}", None, helps.get(name)
                yield from _walk(sub, f"{path} {name}")
        elif not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            yield path, "/".join(action.option_strings) or action.dest, action.help


def test_every_command_and_option_has_help_text():
    missing = [f"{cmd}: {opt or '(command)'}" for cmd, opt, text in _walk(build_parser(), "fsd")
               if not (text and text.strip()) and text != argparse.SUPPRESS]
    assert not missing, "no help text:\n" + "\n".join(missing)
