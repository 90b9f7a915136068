"""Running one benchmark run as a subprocess, in a form a process pool or a Ray worker can
call: it lives in the installed package so every worker (and every Ray node, where reshil
must be installed anyway to run ``reshil train``) can import it."""

from __future__ import annotations

import os
import pathlib
import subprocess
import time


def execute(argv: list[str], log: str) -> dict:
    """Runs ``argv`` with one OpenMP thread, appending its output to ``log``; returns its
    exit status and wall time.

    Example:
        >>> import sys, tempfile
        >>> log = tempfile.mkdtemp() + "/run.log"
        >>> execute([sys.executable, "-c", "print('hello')"], log)["returncode"]
        0
        >>> open(log).read()
        'hello\\n'
    """
    pathlib.Path(log).parent.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    with open(log, "a") as handle:
        code = subprocess.run(argv, stdout=handle, stderr=subprocess.STDOUT,
                              env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode
    return {"returncode": code, "wall_s": time.perf_counter() - start}
