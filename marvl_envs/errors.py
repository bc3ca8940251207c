"""Errors that say what was wrong and what to do, with the closest valid choices first."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class MarvlError(ValueError):
    """Base class of marvl_envs' input errors (a ValueError, so generic handlers still catch it)."""


class RegistryError(MarvlError):
    """A registry file is malformed; the message names the file, the entry and the key."""


class UnknownChoiceError(MarvlError):
    """An unknown task, camera, reward mode or option; the message lists the valid choices."""


class UnknownOptionError(UnknownChoiceError, TypeError):
    """An unknown ``gym.make`` keyword argument.

    Also a TypeError, as Python's own unexpected-keyword error is: clients that pass optional
    keywords and drop them on that TypeError (TorchRL's ``GymEnv`` does with ``frameskip``) then work.
    """


def closest_first(value: str, choices: Iterable[str]) -> list[str]:
    """Valid choices sorted with the closest matches to ``value`` first (then alphabetically)."""
    choices = sorted(set(choices))
    close = difflib.get_close_matches(value, choices, n=max(1, len(choices)), cutoff=0.5)
    return close + [c for c in choices if c not in close]


def unknown_choice(what: str, value: object, choices: Iterable[str], hint: str = "") -> UnknownChoiceError:
    """Build the error for an unknown ``what`` (e.g. "camera"), listing valid choices closest first."""
    return UnknownChoiceError(f"unknown {what} {value!r}; {_valid_choices(value, choices, hint)}")


def unknown_option(owner: str, key: str, choices: Iterable[str], hint: str = "") -> UnknownOptionError:
    """Build the error for an unknown keyword argument ``key`` of ``owner`` (e.g. "MarvlEnv.__init__").

    The message starts as Python's own TypeError does, which is what clients match on.
    """
    return UnknownOptionError(
        f"{owner}() got an unexpected keyword argument {key!r}; {_valid_choices(key, choices, hint)}"
    )


def _valid_choices(value: object, choices: Iterable[str], hint: str) -> str:
    ordered = closest_first(str(value), choices)
    shown = ", ".join(ordered[:12]) + (f", ... ({len(ordered)} in all)" if len(ordered) > 12 else "")
    return f"valid choices (closest first): {shown}" + (f". {hint}" if hint else "")
