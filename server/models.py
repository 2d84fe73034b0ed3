"""Database schema (SQLAlchemy 2 declarative). Migrations live in ``migrations/`` (Alembic).

Personal information never appears in clear in any column: ``Patient.personal`` is an AES-GCM
ciphertext (see :mod:`kinegait.server.crypto`). Visits hold the clinical report (gait measures),
which is keyed by the patient's row id only.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import (
    JSON,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

ROLES = ("admin", "clinician", "patient", "researcher")
#: Scopes an API key may hold; dispatchers get ``upload`` only.
SCOPES = ("upload",)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC).replace(tzinfo=None)


class Base(DeclarativeBase):
    type_annotation_map = {dict: JSON, list: JSON}


class Clinic(Base):
    __tablename__ = "clinics"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class User(Base):
    __tablename__ = "users"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    username: Mapped[str] = mapped_column(String(100), unique=True)
    password_hash: Mapped[str] = mapped_column(String(200))
    role: Mapped[str] = mapped_column(String(20))
    clinic_id: Mapped[int | None] = mapped_column(ForeignKey("clinics.id"), nullable=True)
    patient_id: Mapped[int | None] = mapped_column(ForeignKey("patients.id"), nullable=True)
    active: Mapped[bool] = mapped_column(Boolean, default=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class Token(Base):
    """A bearer token of a person; only its SHA-256 is stored."""

    __tablename__ = "tokens"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"))
    expires_at: Mapped[dt.datetime] = mapped_column(DateTime)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    #: last request made with it (to the minute), for the idle timeout; NULL: none since the log-in
    last_used_at: Mapped[dt.datetime | None] = mapped_column(DateTime, nullable=True, default=None)


class ApiKey(Base):
    """A dispatcher's key ``kgk_<key_id>_<secret>``; only the SHA-256 of the secret (256 random bits) is stored."""

    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    key_id: Mapped[str] = mapped_column(String(32), unique=True)
    secret_hash: Mapped[str] = mapped_column(String(200))
    name: Mapped[str] = mapped_column(String(200), default="")
    clinic_id: Mapped[int] = mapped_column(ForeignKey("clinics.id"))
    scopes: Mapped[list] = mapped_column(JSON, default=list)
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)


class Patient(Base):
    __tablename__ = "patients"
    __table_args__ = (UniqueConstraint("clinic_id", "code", name="uq_patient_clinic_code"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    clinic_id: Mapped[int] = mapped_column(ForeignKey("clinics.id"))
    code: Mapped[str] = mapped_column(String(100), doc="the clinic's local subject code (trial subject id)")
    pseudo_id: Mapped[str] = mapped_column(String(32), unique=True, doc="random id used in research outputs")
    personal: Mapped[bytes] = mapped_column(LargeBinary, doc="AES-GCM ciphertext of the personal fields")
    wrapped_key: Mapped[bytes] = mapped_column(LargeBinary)
    key_version: Mapped[int] = mapped_column(Integer)
    #: the record ``personal`` is bound to (its associated data: id, clinic, code, pseudonymous id;
    #: :func:`kinegait.server.service.record_binding`); NULL: a record stored before, bound to the
    #: pseudonymous id only (re-bound when the server starts and at a key rotation)
    #: (Text: a 100-character non-ASCII code is 600 characters of JSON escapes; String(400) failed on PostgreSQL)
    personal_bound: Mapped[str | None] = mapped_column(Text, nullable=True, default=None)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    visits: Mapped[list[Visit]] = relationship(back_populates="patient", order_by="Visit.id")


class Assignment(Base):
    """A patient assigned to a clinician outside the patient's clinic."""

    __tablename__ = "assignments"
    user_id: Mapped[int] = mapped_column(ForeignKey("users.id"), primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"), primary_key=True)


class Visit(Base):
    __tablename__ = "visits"
    __table_args__ = (UniqueConstraint("patient_id", "content_hash", name="uq_visit_content"),
                      Index("ix_visit_patient_date", "patient_id", "visit_date"))
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    patient_id: Mapped[int] = mapped_column(ForeignKey("patients.id"))
    content_hash: Mapped[str] = mapped_column(String(64), doc="SHA-256 of the canonical report JSON")
    idempotency_key: Mapped[str | None] = mapped_column(String(100), nullable=True, index=True)
    trial: Mapped[str] = mapped_column(String(200))
    label: Mapped[str] = mapped_column(String(100), default="")
    condition: Mapped[str] = mapped_column(String(100), default="")
    visit_date: Mapped[str] = mapped_column(String(32), default="", doc="ISO date from the manifest or upload")
    report: Mapped[dict] = mapped_column(JSON)
    cycle_knee: Mapped[dict | None] = mapped_column(JSON, nullable=True)
    spec: Mapped[str] = mapped_column(Text, default="")
    provenance: Mapped[dict] = mapped_column(JSON, default=dict)
    speed_m_per_s: Mapped[float | None] = mapped_column(Float, nullable=True)
    step_length_si_pct: Mapped[float | None] = mapped_column(Float, nullable=True)
    peak_swing_knee_L_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    peak_swing_knee_R_deg: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow)
    patient: Mapped[Patient] = relationship(back_populates="visits")
    artifacts: Mapped[list[ArtifactFile]] = relationship(back_populates="visit", order_by="ArtifactFile.name")


class ArtifactFile(Base):
    __tablename__ = "artifacts"
    __table_args__ = (UniqueConstraint("visit_id", "name", name="uq_artifact_name"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    visit_id: Mapped[int] = mapped_column(ForeignKey("visits.id"))
    name: Mapped[str] = mapped_column(String(200))
    media_type: Mapped[str] = mapped_column(String(100))
    size: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))
    # Deferred: listing a visit's artifacts must not read their bytes.
    data: Mapped[bytes] = mapped_column(LargeBinary, deferred=True)
    visit: Mapped[Visit] = relationship(back_populates="artifacts")


class ServerSecret(Base):
    """Server secrets (the transport private key) wrapped by the master key like a record."""

    __tablename__ = "server_secrets"
    name: Mapped[str] = mapped_column(String(50), primary_key=True)
    ciphertext: Mapped[bytes] = mapped_column(LargeBinary)
    wrapped_key: Mapped[bytes] = mapped_column(LargeBinary)
    key_version: Mapped[int] = mapped_column(Integer)
    public: Mapped[str] = mapped_column(String(200), default="")


class AuditLog(Base):
    __tablename__ = "audit_log"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[dt.datetime] = mapped_column(DateTime, default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(150))
    role: Mapped[str] = mapped_column(String(20))
    action: Mapped[str] = mapped_column(String(50))
    patient_id: Mapped[int | None] = mapped_column(Integer, nullable=True, index=True)
    visit_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    detail: Mapped[str] = mapped_column(String(500), default="")
    client: Mapped[str] = mapped_column(String(100), default="")
