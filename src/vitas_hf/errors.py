"""
The errors vitas-hf raises for what a user gave it, in one leaf module that imports nothing of the package, so that
any module can raise them without an import cycle.

Two kinds, both `ValueError`s: [`UsageError`], a command's refusal of its arguments, and the [`InputError`] family,
an input (a file, a folder, a checkpoint) that cannot be used, raised by the library where the problem is found.
[`REFUSALS`] is the command line's one table: an error of a type in it is printed as one line
`<command>: error: <message>` with its exit code; any other exception is a bug and keeps its traceback (exit 1).
"""

from __future__ import annotations


class UsageError(ValueError):
    """
    A bad argument or input, found before a command changes anything. Raise it where the problem is found; the
    command line prints its message as one line and exits with 2. `prog` names the command (by default the one run).
    """

    def __init__(self, message: str, prog: str | None = None):
        super().__init__(message)
        self.prog = prog


class InputError(ValueError):
    """An input a user gave that cannot be used; the message names it and says why, in one line."""


class CalibrationError(InputError):
    """A calibration file that cannot be read or describes no usable stereo rig; the message names file and key."""


class CheckpointConversionError(InputError):
    """The checkpoint does not fit the ViTAStereo layout (the message lists what does not)."""


class ImageFileError(InputError):
    """An image file is missing, unreadable or not a decodable image."""


class DisparityFileError(InputError):
    """A disparity file is missing, unreadable or malformed (bad PFM header, truncated data, PNG not 16-bit)."""


class ImagePairingError(InputError):
    """Image files or folders that cannot be paired into stereo pairs (missing views, no images, no known layout)."""


class IncompleteTestSetError(InputError):
    """The input folder lacks test frames of the benchmark (and `--allow-partial` was not given); names them."""


class ModelFileError(InputError):
    """A model folder (or Hub id) that cannot be loaded; the message names it and says why."""


class OutputFileError(InputError):
    """Outputs that would replace an input or an existing file (without `--overwrite`), or cannot be written there."""


class PlyFileError(InputError):
    """A PLY file that cannot be read; the message names it."""


class StereoSampleError(InputError):
    """A record whose files are missing, corrupt or inconsistent; the message names the frame and the file."""


class VideoFileError(InputError):
    """A video that cannot be read, or two videos that do not make a stereo pair (frame counts, sizes)."""


class InputWarning(UserWarning):
    """An input that can be used but looks wrong, or was changed on reading; the command line prints it as one line
    `warning: ...`."""


class CalibrationWarning(InputWarning):
    """A calibration that can be used but looks wrong: an implausible baseline, a principal point off the image."""


class ImageWarning(InputWarning):
    """An image was read with a change the caller should know of (an alpha channel dropped)."""


REFUSALS: dict[type[Exception], int] = {UsageError: 2, InputError: 2}
"""Error type -> the exit code of its one-line message; an exception of no type here keeps its traceback (exit 1)."""


def refusal_exit_code(error: BaseException) -> int | None:
    """The exit code [`REFUSALS`] gives `error` (by its type or a base class), None for any other exception."""
    for kind in type(error).__mro__:
        if kind in REFUSALS:
            return REFUSALS[kind]
    return None


def one_line(error: BaseException) -> str:
    """The error's message on one line (a library's multi-line text joined with spaces)."""
    return " ".join(str(error).split())


__all__ = [
    "REFUSALS",
    "CalibrationError",
    "CalibrationWarning",
    "CheckpointConversionError",
    "DisparityFileError",
    "ImageFileError",
    "ImageWarning",
    "ImagePairingError",
    "IncompleteTestSetError",
    "InputError",
    "InputWarning",
    "ModelFileError",
    "OutputFileError",
    "PlyFileError",
    "StereoSampleError",
    "UsageError",
    "VideoFileError",
    "one_line",
    "refusal_exit_code",
]
