"""The artifact directory: one folder per finished job, published whole or not at all.

A job writes into ``ROOT/.staging/<job>-<random>/`` and, when every file is written, the folder
is renamed to ``ROOT/jobs/<job>/`` (a rename on one file system is atomic). A crash leaves at
most a staging folder, which the next start removes; a job that runs again after a crash
replaces its earlier folder instead of adding a second one.
"""

from __future__ import annotations

import os
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path

from ..compiled.artifact import COMPILED_FILE

__all__ = ["ArtifactStore", "ARTIFACT_MEDIA_TYPES"]

ARTIFACT_MEDIA_TYPES = {
    "corrected.png": "image/png",
    "corrected.npy": "application/octet-stream",
    "retina_defect_free.png": "image/png",
    "retina_defective.png": "image/png",
    "retina_corrected.png": "image/png",
    COMPILED_FILE: "application/octet-stream",
    COMPILED_FILE + ".json": "application/json",
}
"""Every file a job publishes, with the media type it is served as."""


class ArtifactStore:
    """Files of finished jobs under one root folder."""

    def __init__(self, root):
        self.root = Path(root)

    @property
    def _staging_root(self) -> Path:
        return self.root / ".staging"

    def job_dir(self, job_id: int) -> Path:
        return self.root / "jobs" / str(int(job_id))

    @contextmanager
    def staging(self, job_id: int):
        """Yield an empty folder to write a job's files into; publish it when the block succeeds."""
        tmp = self._staging_root / f"{int(job_id)}-{uuid.uuid4().hex}"
        tmp.mkdir(parents=True)
        try:
            yield tmp
            final = self.job_dir(job_id)
            final.parent.mkdir(parents=True, exist_ok=True)
            if final.exists():  # an earlier attempt published, then the server died before recording it
                shutil.rmtree(final)
            os.replace(tmp, final)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def clean_staging(self, job_id: int | None = None) -> int:
        """Remove leftovers of interrupted jobs (of one job, or all); returns how many were removed.

        Call it for a job when claiming it (any staging folder of that job belongs to a dead
        attempt), and for all when no other server shares the folder.
        """
        if not self._staging_root.exists():
            return 0
        pattern = "*" if job_id is None else f"{int(job_id)}-*"
        leftovers = list(self._staging_root.glob(pattern))
        for path in leftovers:
            shutil.rmtree(path, ignore_errors=True)
        return len(leftovers)

    def file(self, job_id: int, name: str) -> Path | None:
        """Path of a published artifact, or None when the name is not an artifact or is missing."""
        if name not in ARTIFACT_MEDIA_TYPES:
            return None
        path = self.job_dir(job_id) / name
        return path if path.is_file() else None

    def published_jobs(self) -> list[int]:
        folder = self.root / "jobs"
        return sorted(int(p.name) for p in folder.iterdir()) if folder.exists() else []

    def check_writable(self) -> None:
        """Raise OSError when the root cannot be written."""
        self._staging_root.mkdir(parents=True, exist_ok=True)
        probe = self._staging_root / f"probe-{uuid.uuid4().hex}"
        probe.write_bytes(b"")
        probe.unlink()
