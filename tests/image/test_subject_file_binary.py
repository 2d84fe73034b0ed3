"""A subject file that is not text is refused with its name, not a UnicodeDecodeError traceback."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from kinegait.stages.common.subject_dims import SubjectFileError, load_subject_file


def test_binary_subject_file_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "S01.yaml"
    f.write_bytes(b"\x02\x50\x0e\x00\x80\xbf")  # e.g. a C3D passed to `kinegait subject apply`
    with pytest.raises(SubjectFileError, match=re.escape(f"{f}: cannot read subject file: not a UTF-8 text file "
                                                         "(byte 4 is 0x80)")):
        load_subject_file(f)
