"""File modes of what the library saves: the umask's, as for any file a program creates."""

from __future__ import annotations

import os
from pathlib import Path


def apply_umask_mode(folder: str | os.PathLike, pattern: str = "*.safetensors") -> None:
    """
    Gives the files of `folder` that match `pattern` the mode a new file gets under this process's umask (0644 under
    umask 022). safetensors 0.8 writes through a temporary file created with mode 0600 and renames it into place,
    whatever the umask (safetensors issue #782), so a saved model would be unreadable to other users, a container's
    user or a web server, unlike the `config.json` beside it.
    """
    umask = os.umask(0o077)  # reading the umask sets it: a strict one for the instant until it is put back
    os.umask(umask)
    for path in Path(folder).glob(pattern):
        os.chmod(path, 0o666 & ~umask)


__all__ = ["apply_umask_mode"]
