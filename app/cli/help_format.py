"""Help formatting shared by the subcommands: each option states its default once, if it has one.

argparse's ``ArgumentDefaultsHelpFormatter`` appends ``(default: X)`` to every option, so a help
text that already explains its default repeats it, and options without one print
``(default: None)`` (or ``False`` for flags). :class:`DefaultsHelpFormatter` appends the
default only when the help text does not mention one and there is a value worth printing.
"""

from __future__ import annotations

import argparse
import re

#: A help text that already says what the default is ("(default: ...)", "; default: ...").
_SAYS_DEFAULT = re.compile(r"\bdefault\b(?!\s+params)", re.IGNORECASE)


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """Append ``(default: X)`` to an option's help unless it has no default worth printing.

    Nothing is appended to positionals, flags (``store_true`` and friends), options whose
    default is ``None`` or an empty list (there is none), or help texts that already mention
    their default.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            not action.option_strings
            or action.nargs == 0
            or default is None
            or default is argparse.SUPPRESS
            or (isinstance(default, list | tuple) and not default)
            or "%(default)" in text
            or _SAYS_DEFAULT.search(text)
        ):
            return action.help
        return text + " (default: %(default)s)"
