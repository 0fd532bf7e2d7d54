"""The help format of every `koi` command: the description as written, and every option's default
shown (added as "(default: X)" where the option's own help does not already say it)."""

from __future__ import annotations

import argparse


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if not action.option_strings or "default" in text.lower() or action.default in (None, False, argparse.SUPPRESS):
            return text
        if isinstance(action.default, (list, tuple)) and not action.default:
            return text
        return f"{text} (default: %(default)s)"
