"""
A Python that has imported `vitas_hf` already, for the documentation's shell blocks (`tests/test_docs.py`): each
`vitas-hf ...` or `python SCRIPT.py ...` command a block runs is a process forked from this server, with the
command's arguments, folder, environment and standard streams, instead of a new interpreter that spends 3-4 s
importing torch and transformers before it starts. Everything after the imports is the command's own: its
`__main__`, its exit code, what it prints.

    python -m tests.helpers.warm_python SOCKET     # serves until killed; prints "ready" once listening

[`write_client`] writes the `vitas-hf` and `python` programs a block finds first on its PATH; `python` with anything
but a script (`-c`, `-m`, no argument) runs the real interpreter.
"""

from __future__ import annotations

import json
import os
import runpy
import socket
import sys
import traceback
from pathlib import Path

__all__ = ["serve", "write_client"]

CLIENT = """#!{python} -IS
import json, os, socket, sys

arguments = sys.argv[1:]
if {program!r} == "python" and not (arguments and arguments[0].endswith(".py")):
    os.execv({python!r}, [{python!r}, *arguments])
connection = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
connection.connect({socket_path!r})
request = {{"program": {program!r}, "argv": [sys.argv[0], *arguments], "cwd": os.getcwd(), "env": dict(os.environ)}}
socket.send_fds(connection, [json.dumps(request).encode()], [0, 1, 2])
sys.exit(int(connection.recv(16) or b"1"))
"""


def write_client(bin_dir: Path, socket_path: Path) -> None:
    """Writes `bin_dir/vitas-hf` and `bin_dir/python`, which run their command in the server at `socket_path`."""
    for program in ("vitas-hf", "python"):
        path = bin_dir / program
        path.write_text(CLIENT.format(python=sys.executable, program=program, socket_path=str(socket_path)))
        path.chmod(0o755)


def _run(request: dict, streams: list[int]) -> int:
    """In the forked process: takes over the client's streams, folder and environment, runs the command."""
    for number, stream in enumerate(streams):
        os.dup2(stream, number)
        os.close(stream)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    sys.argv = request["argv"] if request["program"] == "vitas-hf" else request["argv"][1:]
    try:
        if request["program"] == "vitas-hf":
            from vitas_hf.cli import main

            sys.path[0] = str(Path(sys.argv[0]).parent)
            code = main(sys.argv[1:])
        else:
            sys.path[0] = str(Path(sys.argv[0]).resolve().parent)  # as `python SCRIPT` puts the script's folder first
            runpy.run_path(sys.argv[0], run_name="__main__")
            code = 0
    except SystemExit as exit:
        code = exit.code if isinstance(exit.code, int) else (0 if exit.code is None else 1)
        if not isinstance(exit.code, int | None):
            print(exit.code, file=sys.stderr)
    except BaseException:  # noqa: BLE001 - an uncaught exception ends a Python process with its traceback and 1
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    return code or 0


def serve(socket_path: str) -> None:
    """Imports the package, then forks one process per request, one at a time, and answers with its exit code."""
    import vitas_hf.cli  # noqa: F401 - torch, transformers and the package: the imports every command pays for

    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(socket_path)
    listener.listen()
    print("ready", flush=True)
    while True:
        connection, _ = listener.accept()
        message, streams, _, _ = socket.recv_fds(connection, 1 << 20, 3)
        pid = os.fork()
        if pid == 0:
            listener.close()
            code = _run(json.loads(message), streams)
            connection.send(str(code).encode())
            os._exit(code)
        for stream in streams:
            os.close(stream)
        os.waitpid(pid, 0)
        connection.close()


if __name__ == "__main__":
    serve(sys.argv[1])
