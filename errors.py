"""Exceptions raised by rectify.

One flat hierarchy. Every error a user can cause derives from :class:`RectifyError`, so the CLI
turns it into a one-line message and a non-zero exit instead of a traceback. Input-validation
errors also derive from the builtin they refine (``ValueError``, ``RuntimeError``, ...), so code
written against plain Python exceptions keeps working.
"""

from __future__ import annotations


class RectifyError(Exception):
    """Base class of every error rectify raises on purpose (bad input, bad state, bad file)."""


class ScenarioValidationError(RectifyError, ValueError):
    """A scenario's tensors violate the schema (shape, dtype, NaN, target, dt). Names the field."""


class HorizonError(RectifyError, ValueError):
    """A horizon is not a positive multiple of ``dt`` or does not divide ``H_pred``."""


class ActionError(RectifyError, ValueError):
    """An action has the wrong keys, shape or dtype, or holds NaN/inf."""


class EpisodeFinishedError(RectifyError, RuntimeError):
    """``step`` was called on an episode that already terminated; call ``reset`` first."""


class DatasetError(RectifyError, ValueError):
    """A prepared dataset or raw data file is missing, truncated, corrupt or of another version."""


class CheckpointError(RectifyError, ValueError):
    """A checkpoint file is missing, corrupt, or does not match the model it is loaded into."""


class RunMismatchError(RectifyError, ValueError):
    """A results folder holds a run of another setup, which a resume would reuse as if current."""


class ConfigError(RectifyError, ValueError):
    """A configuration value is invalid (a non-finite or out-of-range hyperparameter, an unknown
    name, a device this machine does not have). Names the field or option."""


class TrainingDivergedError(RectifyError, RuntimeError):
    """The loss, the gradients or the weights became NaN or inf; training stopped before saving them."""


class UnsafePickleError(DatasetError):
    """A pickle asked to construct something other than numpy arrays and builtin containers."""


class DependencyNotInstalled(RectifyError, ImportError):
    """An optional dependency (an extra such as ``rectify[nuscenes]``) is missing."""


class OutputError(RectifyError, OSError):
    """A file or folder could not be written (a full disk, an I/O error, a read-only or missing
    path). Names the path; the command leaves its output as it was before it started."""


class OutputPathError(RectifyError, ValueError):
    """An output path would write over one of the command's inputs, or into or over a prepared
    dataset or a run folder other than the command's own output (:func:`rectify.io.check_output`)."""


class InputFileError(RectifyError, ValueError):
    """An input file is missing, not a regular file (a FIFO, a device), or larger than the limit its
    reader sets; refused before it is opened (:func:`rectify.io.check_regular_file`)."""


class OutcomesError(RectifyError, ValueError):
    """An ``outcomes.npz`` is truncated, corrupt, or its arrays disagree with its model and H_step lists."""


class RolloutLogError(RectifyError, ValueError):
    """A rollout log (``rollouts/*.npz`` of ``rectify eval --save-rollouts``) is truncated, corrupt,
    not a rollout log, or of a format version this rectify does not read."""
