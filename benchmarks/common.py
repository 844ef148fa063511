"""What every benchmark shares: the held-out split and the provenance block of its result file."""

import contextlib
import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path

HELD_OUT_EPISODES = "196-205"  # the recipes train on Push-T episodes 0-195


def parse_episodes(text: str) -> list[int]:
    """``"196-205"`` -> [196, ..., 205]; ``"7"`` -> [7]."""
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def _commit() -> str:
    """HEAD of this checkout, with ``-dirty`` when tracked files differ from it."""
    repo = Path(__file__).resolve().parents[1]

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=repo, capture_output=True, text=True, check=True
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    if git("status", "--porcelain", "--untracked-files=no"):
        commit += "-dirty"
    return commit


# read when a benchmark starts: a run of hours records the code it ran, not what the tree holds
# by the time it writes its result
COMMIT_AT_START = _commit()


def provenance() -> dict:
    """The commit the run started from (with ``-dirty`` when the tree had changes), the command and the machine."""
    import lerobot
    import torch

    commit = COMMIT_AT_START
    cpu = platform.processor() or platform.machine()
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    return {
        "commit": commit,
        "command": shlex.join([Path(sys.executable).name, "-m", _module_name(), *sys.argv[1:]]),
        "machine": {
            "cpu": cpu,
            "cores": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
            "python": platform.python_version(),
            "torch": torch.__version__,
            "lerobot": getattr(lerobot, "__version__", "unknown"),
        },
    }


def _module_name() -> str:
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    return spec.name if spec is not None else sys.argv[0]
