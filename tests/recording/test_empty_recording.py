"""An empty recording file says it is empty, not that its format is unknown."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from kinegait.stages.common.recording import RecordingError
from kinegait.stages.source.recording import open_recording


@pytest.mark.parametrize("name", ["walk.mkv", "walk.bin"])  # an empty .bag: the bag reader says so
def test_empty_file_says_it_is_empty(tmp_path: Path, name: str) -> None:
    f = tmp_path / name
    f.write_bytes(b"")  # was "not a recognised recording (expected a frame directory ...)"
    with pytest.raises(RecordingError, match=re.escape(f"{name}: the file is empty (0 bytes")):
        open_recording(f)
