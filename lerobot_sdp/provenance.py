"""What made a result file: the command, the package's commit and the machine."""

import os
import platform
import subprocess
import sys
from pathlib import Path


def provenance(prog: str | None = None, argv: list[str] | None = None) -> dict:
    """The command (``prog`` and ``argv``, by default this process's own), the commit of the
    checkout the package runs from (None when it is installed from a wheel), and the machine."""
    import torch

    here = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    prog = prog or Path(sys.argv[0]).name
    argv = sys.argv[1:] if argv is None else argv
    return {
        "command": " ".join([prog, *argv]),
        "commit": commit,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "python": platform.python_version(),
    }
