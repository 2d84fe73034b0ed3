"""Media types of visit artifacts (no dependencies: the dispatcher imports it too).

``mimetypes`` guesses from the system's tables: ``.c3d`` is ``chemical/x-chem3d`` there (a
chemistry format) and ``.trc`` is unknown. The C3D community has no registered media type; C3D
files are served as ``application/octet-stream`` (a download, as Mokka and Nexus users expect).
"""

from __future__ import annotations

from pathlib import PurePath

#: suffix -> media type of the artifacts kinegait writes (and a few a clinic may add)
ARTIFACT_MEDIA_TYPES: dict[str, str] = {
    ".c3d": "application/octet-stream",
    ".trc": "text/plain; charset=utf-8",  # OpenSim marker trajectories, tab-separated text
    ".mot": "text/plain; charset=utf-8",
    ".sto": "text/plain; charset=utf-8",
    ".csv": "text/csv; charset=utf-8",
    ".json": "application/json",
    ".html": "text/html; charset=utf-8",
    ".htm": "text/html; charset=utf-8",
    ".txt": "text/plain; charset=utf-8",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".svg": "image/svg+xml",
    ".pdf": "application/pdf",
    ".zip": "application/zip",
}
DEFAULT_MEDIA_TYPE = "application/octet-stream"


def artifact_media_type(name: str) -> str:
    """The media type of the artifact file ``name``, by its suffix (any case); unknown suffixes
    (and a client's claimed type, which is not trusted) are ``application/octet-stream``."""
    return ARTIFACT_MEDIA_TYPES.get(PurePath(name).suffix.lower(), DEFAULT_MEDIA_TYPE)
