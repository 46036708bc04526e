"""What a configuration error is, and how its message names the setting at fault.

A setting comes from a file or from the command line; the error names a file's key by its
dotted path (``'dp.max_grad_norm'``) and a command-line setting by its flag
(``--max-grad-norm``), so that the user finds it where they wrote it.
"""

from __future__ import annotations

from dataclasses import dataclass


class ConfigError(ValueError):
    """A configuration problem the user can fix; the CLI prints it and exits with code 2."""


# The command line's flags that are not spelled after their key's last part.
FLAG_NAMES = {"model.kind": "--model"}


@dataclass(frozen=True)
class SettingsOrigin:
    """Where settings come from, as the errors name it: a file's keys by their dotted path,
    the command line's by the flag (``override``'s keys, ``--max-grad-norm`` for
    ``dp.max_grad_norm``, the spelling of ``fedskill-secure train``'s options)."""

    label: str
    flags: frozenset[str] = frozenset()  # the dotted keys the command line has a flag for
    given: frozenset[str] = frozenset()  # those of them the user gave

    def __str__(self) -> str:
        return self.label

    def name(self, path: str) -> str:
        if path in self.flags:
            return FLAG_NAMES.get(path, "--" + path.rsplit(".", 1)[-1].replace("_", "-"))
        return f"'{path}'"
