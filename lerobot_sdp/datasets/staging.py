"""Write a LeRobotDataset so that an error or a Ctrl-C never leaves a half-written one, and never
deletes or replaces what the command did not create."""

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path


def outcome_and_image_features(image_shape: tuple[int, int, int] | None) -> dict:
    """The features every demonstration dataset here shares: ``next.reward`` / ``success`` /
    ``done`` after each frame's action, and ``observation.image`` (PNG frames) when
    ``image_shape`` is given."""
    features = {
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    if image_shape is not None:
        features["observation.image"] = {
            "dtype": "image",
            "shape": tuple(image_shape),
            "names": ["height", "width", "channel"],
        }
    return features


class OutputFolderError(ValueError):
    """An output folder that a command must not write: it overlaps an input, or it cannot be written."""


def check_output_folder(root: str | Path, overwrite: bool = False, inputs: Iterable[str | Path] = ()) -> Path:
    """The resolved ``root`` if a dataset may be written there, else a clear error that names it.

    Refused: a ``root`` that is, lies inside or contains one of ``inputs`` (writing would delete
    or mix with what the command reads); an existing ``root`` without ``overwrite``, or one that
    is not a LeRobotDataset (no ``meta/info.json``: ``overwrite`` replaces only a dataset); a
    ``root`` whose nearest existing parent is not a writable folder.
    """
    root = Path(root).expanduser().resolve()
    for source in inputs:
        source = Path(source).expanduser().resolve()
        if root == source or root.is_relative_to(source) or source.is_relative_to(root):
            raise OutputFolderError(
                f"the output folder {root} overlaps the input {source}; writing there would delete or "
                "change the input. Choose an output folder outside it."
            )
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"{root} already exists; pass --overwrite to replace it")
        if not (root / "meta" / "info.json").is_file():
            raise OutputFolderError(
                f"{root} exists and is not a LeRobotDataset (no meta/info.json); --overwrite replaces "
                "only a dataset. Remove it yourself or choose another output folder."
            )
    parent = root.parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputFolderError(f"cannot write {root}: {parent} is a file, not a folder.")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputFolderError(f"cannot write {root}: no permission to write in {parent}.")
    return root


@contextlib.contextmanager
def staged_dataset(
    root: str | Path, overwrite: bool = False, inputs: Iterable[str | Path] = (), **create_kwargs
) -> Iterator:
    """``LeRobotDataset.create(root=<staging folder beside root>, use_videos=False, **create_kwargs)``.

    ``root`` is checked first (:func:`check_output_folder`). On a clean exit the dataset is
    finalized and moved to ``root`` (replacing an existing dataset only with ``overwrite``); on
    any exception, KeyboardInterrupt included, the staging folder is removed and ``root`` is left
    as it was.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = check_output_folder(root, overwrite, inputs)
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.partial-", dir=root.parent))
    except OSError as e:
        raise OutputFolderError(f"cannot write {root}: {e.strerror or e}") from e
    dataset = None
    try:
        try:
            dataset = LeRobotDataset.create(root=staging / "dataset", use_videos=False, **create_kwargs)
        except OSError as e:
            raise OutputFolderError(f"cannot write {root}: {e.strerror or e}") from e
        yield dataset
        try:
            dataset.finalize()
            if root.exists():
                shutil.rmtree(root)
            (staging / "dataset").rename(root)
        except OSError as e:
            raise OutputFolderError(f"cannot write {root}: {e.strerror or e}") from e
    finally:
        if dataset is not None:
            # close the parquet writers first: left open, they write their files on garbage
            # collection, after the staging folder is gone, and so recreate it
            with contextlib.suppress(Exception):
                dataset.finalize()
        shutil.rmtree(staging, ignore_errors=True)
