"""Artifacts are stored and served with media types by suffix (mimetypes said chemical/x-chem3d for .c3d)."""

from __future__ import annotations

from kinegait.server.demo import synthetic_report
from kinegait.server.media import artifact_media_type
from kinegait.server.models import ArtifactFile
from sqlalchemy import select


def test_media_type_table() -> None:
    assert artifact_media_type("trajectories.c3d") == "application/octet-stream"
    assert artifact_media_type("TRAJ.C3D") == "application/octet-stream"
    assert artifact_media_type("trajectories.trc").startswith("text/plain")
    assert artifact_media_type("spatiotemporal.csv").startswith("text/csv")
    assert artifact_media_type("report.html").startswith("text/html")
    assert artifact_media_type("gait.json") == "application/json"
    assert artifact_media_type("x.exe") == artifact_media_type("noext") == "application/octet-stream"


def test_uploads_are_typed_by_name_and_old_rows_served_by_name(world) -> None:  # type: ignore[no-untyped-def]
    files = [("trajectories.c3d", b"\x02\x50" + bytes(510)), ("trajectories.trc", b"PathFileType\t4\n"),
             ("evil.bin", b"<script>")]
    r = world.upload("dispA", "A001", synthetic_report("A001-v9", "A001", seed=9), files=files)
    assert r.status_code == 201, r.text
    vid = r.json()["visit_id"]
    h = world.h("docA")
    listed = {a["name"]: a["media_type"] for a in world.client.get(f"/api/v1/visits/{vid}", headers=h).json()["artifacts"]}
    assert listed["trajectories.c3d"] == "application/octet-stream" and listed["evil.bin"] == "application/octet-stream"
    assert listed["trajectories.trc"].startswith("text/plain")
    with world.svc.sessions() as s:  # a row stored by an earlier version with mimetypes' guess
        a = s.scalar(select(ArtifactFile).where(ArtifactFile.visit_id == vid, ArtifactFile.name == "trajectories.c3d"))
        assert a.media_type == "application/octet-stream"
        a.media_type = "chemical/x-chem3d"
        s.commit()
    got = world.client.get(f"/api/v1/visits/{vid}/artifacts/trajectories.c3d", headers=h)
    assert got.status_code == 200 and got.headers["content-type"] == "application/octet-stream"
    assert got.headers["content-disposition"] == 'attachment; filename="trajectories.c3d"'
