"""A pipeline spec that is not text (a C3D given by mistake) is a spec error, not a traceback."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from kinegait.cli import get_app


def test_binary_spec_is_a_spec_error(tmp_path: Path) -> None:
    spec = tmp_path / "walk.yaml"
    spec.write_bytes(b"\x02\x50\x0e\x00\x00\x00\x01\x00\x4e\x00\x0a\x00\x00\x00\x80\xbf")  # a C3D's first bytes
    res = CliRunner().invoke(get_app(), ["validate", str(spec)])
    assert res.exit_code == 2, res.output
    assert isinstance(res.exception, SystemExit)  # was UnicodeDecodeError out of load_spec_dict
    assert f"cannot read pipeline spec {spec}: not a UTF-8 text file (byte 14 is 0x80)" in res.output
