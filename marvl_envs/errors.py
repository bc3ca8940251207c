"""Every error marvl_envs raises on purpose, in one family; each message says what was wrong and what to do.

:class:`MarvlError` is the base. Under it are two branches, and every other class here is in exactly one:

- :class:`MarvlInputError` (also a ``ValueError``): the caller's input is wrong -- an argument, a ``gym.make``
  option, a registry or calibration file, a data folder -- and changing that input fixes it.
- :class:`MarvlRuntimeError` (also a ``RuntimeError``): the input is valid but this machine or process cannot
  carry it out -- a simulator or package that is not installed, weights that cannot be fetched offline, a render
  worker that died. The same call works elsewhere, or after the environment is fixed.

``except MarvlError`` catches both; ``except ValueError`` catches input errors only (as it always did), so a
runtime failure is never mistaken for bad input. The modules that raise these errors re-export them under their
old names (``from marvl_envs.goals import GoalError`` keeps working).

::

    MarvlError
    +-- MarvlInputError (ValueError)
    |   +-- RegistryError
    |   +-- UnknownChoiceError
    |   |   +-- UnknownOptionError (TypeError)
    |   +-- ConditionError
    |   +-- GoalError
    |   +-- CalibrationError
    |   |   +-- CalibrationNotFound, CalibrationCorrupt, CalibrationStale
    |   +-- BackboneError
    |   +-- DatasetError
    |   +-- FinetuneError
    +-- MarvlRuntimeError (RuntimeError)
        +-- MissingBackendError (ImportError)
        +-- BackboneUnavailable
        +-- RenderWorkerError
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

__all__ = [
    "BackboneError",
    "BackboneUnavailable",
    "CalibrationCorrupt",
    "CalibrationError",
    "CalibrationNotFound",
    "CalibrationStale",
    "ConditionError",
    "DatasetError",
    "FinetuneError",
    "GoalError",
    "MarvlError",
    "MarvlInputError",
    "MarvlRuntimeError",
    "MissingBackendError",
    "RegistryError",
    "RenderWorkerError",
    "UnknownChoiceError",
    "UnknownOptionError",
    "closest_first",
    "unknown_choice",
    "unknown_option",
]


class MarvlError(Exception):
    """Base class of every error marvl_envs raises on purpose; catch it to handle them all.

    Not a ``ValueError`` itself: only the input branch is. Raise one of the two branches (or a class under them),
    never this class directly.
    """


class MarvlInputError(MarvlError, ValueError):
    """The caller's input is wrong: an argument, an option, a file or folder passed in; the message names it.

    A ``ValueError``, so generic handlers (``except ValueError``, argparse-style callers) keep catching input errors.
    """


class MarvlRuntimeError(MarvlError, RuntimeError):
    """Valid input that cannot be carried out here: something missing or broken in this machine or process.

    A ``RuntimeError``, not a ``ValueError``: the fix is in the environment (install, download, restart), not in
    the arguments.
    """


# --- input errors -------------------------------------------------------------------------------------------------


class RegistryError(MarvlInputError):
    """A registry file is malformed; the message names the file, the entry and the key."""


class UnknownChoiceError(MarvlInputError):
    """An unknown task, camera, reward mode or option; the message lists the valid choices."""


class UnknownOptionError(UnknownChoiceError, TypeError):
    """An unknown ``gym.make`` keyword argument.

    Also a TypeError, as Python's own unexpected-keyword error is: clients that pass optional
    keywords and drop them on that TypeError (TorchRL's ``GymEnv`` does with ``frameskip``) then work.
    """


class ConditionError(MarvlInputError):
    """A condition string does not follow ``signal op number [and ...]``.

    Input: condition strings come from registry files and ``register_file`` (it used to be a plain ValueError,
    outside the family).
    """


class GoalError(MarvlInputError):
    """Goal images are missing, unreadable, stale, or an oracle could not reach a stage.

    Input: goal images are data the task names (shipped, regenerated with ``marvl goals``, or given by a user
    registry file), and an oracle that misses a stage points at the task's stage conditions; the message says
    which file or stage and how to regenerate it.
    """


class CalibrationError(MarvlInputError):
    """Base class: a calibration file cannot be used.

    Input: the file is one the caller passed (``calibration=...``) or wrote with ``marvl calibrate``; the fix is
    another file or a recalibration, named in the message.
    """


class CalibrationNotFound(CalibrationError):
    """No file at the path."""


class CalibrationCorrupt(CalibrationError):
    """Unreadable, wrong format/version, checksum mismatch or invalid theta."""


class CalibrationStale(CalibrationError):
    """Valid file, but computed for a different key (task, camera, backbone, params...)."""


class BackboneError(MarvlInputError):
    """A backbone spec is malformed or names something that does not exist, or its files are not what they claim
    (a bad config, a sha256 mismatch).

    Input: the spec, precision or runtime the caller chose (or the folder it names) is wrong. A valid spec whose
    weights are only missing here is :class:`BackboneUnavailable`, a runtime error and not a BackboneError.
    """


class DatasetError(MarvlInputError):
    """A multi-view data set cannot be written or read; the message names the file and what to do.

    Input: the collect configuration, the ``--out`` target or the data folder passed to ``marvl finetune``.
    """


class FinetuneError(MarvlInputError):
    """A fine-tuning run cannot start or resume; the message says why and what to do.

    Input: the ``--out`` folder holds something else, or a run with other settings (pass ``--overwrite``).
    """


# --- runtime errors -----------------------------------------------------------------------------------------------


class MissingBackendError(MarvlRuntimeError, ImportError):
    """A backend's simulator is not installed; the message names the pip extra to install.

    Runtime: the env id is valid, this Python lacks the package (``pip install 'marvl-envs[<extra>]'`` fixes it).
    Also an ImportError, so ``except ImportError`` around an optional simulator keeps working.
    """


class BackboneUnavailable(MarvlRuntimeError):
    """A valid backbone whose weights or packages cannot be obtained here (offline, missing file, missing package).

    Runtime: the spec is valid (a registry file naming it registers), it only cannot be built on this machine now:
    the message names the download, file or package that fixes it. Not a :class:`BackboneError` (an input error)
    any more: catch ``(BackboneError, BackboneUnavailable)`` or :class:`MarvlError` for both.
    """


class RenderWorkerError(MarvlRuntimeError):
    """A render worker died, raised, or stopped answering; the vector env cannot continue.

    Runtime: a worker process failed (killed, crashed, hung), not the caller's input; make a new vector env.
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
