"""Lay out a local Hugging Face cache exactly as ``huggingface_hub`` leaves a model download."""

import hashlib
import os
import shutil
from pathlib import Path

LFS_SUFFIXES = (".safetensors", ".bin", ".pt", ".pth")


def _git_blob_sha1(data: bytes) -> str:
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def publish_to_cache(local_dir: Path, repo_id: str, cache_dir: Path, commit: str = "a" * 40) -> Path:
    """Copy a ``save_pretrained`` folder into ``cache_dir`` as the snapshot ``commit`` of ``repo_id``.

    models--{org}--{name}/blobs/<etag>, snapshots/<commit>/<file> -> ../../blobs/<etag>,
    refs/main holding the commit: the layout ``hf_hub_download`` reads in offline mode.
    """
    repo_dir = Path(cache_dir) / f"models--{repo_id.replace('/', '--')}"
    blobs, snapshot = repo_dir / "blobs", repo_dir / "snapshots" / commit
    blobs.mkdir(parents=True, exist_ok=True)
    snapshot.mkdir(parents=True, exist_ok=True)
    for path in sorted(Path(local_dir).iterdir()):
        if not path.is_file():
            continue
        data = path.read_bytes()
        etag = hashlib.sha256(data).hexdigest() if path.suffix in LFS_SUFFIXES else _git_blob_sha1(data)
        shutil.copyfile(path, blobs / etag)
        link = snapshot / path.name
        link.symlink_to(os.path.relpath(blobs / etag, snapshot))
    (repo_dir / "refs").mkdir(exist_ok=True)
    (repo_dir / "refs" / "main").write_text(commit)
    return repo_dir
