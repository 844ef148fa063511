"""Write a LeRobotDataset so that an error or a Ctrl-C never leaves a half-written one."""

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def staged_dataset(root: str | Path, overwrite: bool = False, **create_kwargs) -> Iterator:
    """``LeRobotDataset.create(root=<staging folder beside root>, use_videos=False, **create_kwargs)``.

    On a clean exit the dataset is finalized and moved to ``root`` (replacing it only with
    ``overwrite``); on any exception, KeyboardInterrupt included, the staging folder is removed
    and ``root`` is left as it was.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).expanduser().resolve()
    if root.exists() and not overwrite:
        raise FileExistsError(f"{root} already exists; pass --overwrite to replace it")
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    dataset = None
    try:
        dataset = LeRobotDataset.create(root=staging / "dataset", use_videos=False, **create_kwargs)
        yield dataset
        dataset.finalize()
        if root.exists():
            shutil.rmtree(root)
        (staging / "dataset").rename(root)
    finally:
        if dataset is not None:
            # close the parquet writers first: left open, they write their files on garbage
            # collection, after the staging folder is gone, and so recreate it
            with contextlib.suppress(Exception):
                dataset.finalize()
        shutil.rmtree(staging, ignore_errors=True)
