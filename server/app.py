"""The FastAPI application: the JSON API under ``/api/v1`` and the clinician viewer under ``/app``.

Authentication: ``Authorization: Bearer <token>`` (people, from ``POST /api/v1/auth/token``) or
``Authorization: Bearer kgk_...`` (dispatcher API keys). The viewer uses the same token in an
HttpOnly, SameSite=Strict cookie, which is honoured for GET requests only (no cross-site writes).
Every error answers ``{"detail": "..."}`` with a 4xx status.
"""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import Depends, FastAPI, File, Form, Header, HTTPException, Path, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from kinegait.server import metrics
from kinegait.server.media import artifact_media_type
from kinegait.server.models import ROLES, ArtifactFile, AuditLog, Patient, Visit
from kinegait.server.service import (
    ERROR_CODE_HEADER,
    PERSONAL_FIELDS,
    Principal,
    Service,
    ServiceError,
    Settings,
    check_personal,
)
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import func, select
from sqlalchemy.orm import defer, selectinload
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from kinegait import __version__

log = logging.getLogger("kinegait.server")
COOKIE = "kg_session"
MAX_ID = 2**31 - 1
def id_path() -> Any:
    """A fresh positive int path parameter (FieldInfo objects must not be shared)."""
    return Path(ge=1, le=MAX_ID)


# ------------------------------------------------------------------------------ API models
class _Out(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LoginIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=1, max_length=200)
    password: str = Field(min_length=1, max_length=1000)


class TokenOut(_Out):
    access_token: str
    token_type: str = "bearer"
    expires_at: str
    role: str


class MeOut(_Out):
    kind: str
    role: str
    name: str
    clinic_id: int | None = None
    patient_id: int | None = None


class TransportKeyOut(_Out):
    alg: str
    public_key: str = Field(description="X25519 public key, base64")
    kid: str
    clinic_id: int | None = Field(None, description="asked with a dispatcher's API key: its clinic's id, which "
                                                    "the dispatcher binds its sealed boxes to")


class UploadOut(_Out):
    visit_id: int
    patient_id: int
    created: bool
    artifacts_added: int
    artifacts_kept: list[str] = Field(default_factory=list, description="names already stored with other content "
                                                                         "(the first copy is kept)")
    content_hash: str


class PatientOut(_Out):
    id: int
    code: str
    clinic_id: int
    name: str | None = None
    visits: int
    last_visit: str | None = None


class PatientDetail(PatientOut):
    date_of_birth: str | None = None
    mrn: str | None = None
    notes: str | None = None


class PersonalPatch(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str | None = Field(None, max_length=200)
    date_of_birth: str | None = Field(None, max_length=10, description="YYYY-MM-DD")
    mrn: str | None = Field(None, max_length=64)
    notes: str | None = Field(None, max_length=5000)


class ArtifactOut(_Out):
    name: str
    media_type: str
    size: int
    sha256: str


class VisitOut(_Out):
    id: int
    patient_id: int
    trial: str
    label: str
    condition: str
    visit_date: str
    speed_m_per_s: float | None = None
    step_length_si_pct: float | None = None
    peak_swing_knee_L_deg: float | None = None
    peak_swing_knee_R_deg: float | None = None
    artifacts: list[ArtifactOut] = Field(default_factory=list)


class VisitDetail(VisitOut):
    report: dict[str, Any]
    cycle_knee: dict[str, Any] | None = None
    spec: str = ""
    provenance: dict[str, Any] = Field(default_factory=dict)


class ProgressPoint(_Out):
    visit_id: int
    visit_date: str
    label: str
    speed_m_per_s: float | None = None
    step_length_si_pct: float | None = None
    peak_swing_knee_L_deg: float | None = None
    peak_swing_knee_R_deg: float | None = None


class ProgressOut(_Out):
    patient_id: int
    series: list[ProgressPoint]


class ClinicIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=200)


class UserIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=1, max_length=200)
    password: str = Field(min_length=8, max_length=1000)
    role: str = Field(description=f"one of {', '.join(ROLES)}")
    clinic: str | None = Field(None, max_length=200)
    patient_id: int | None = Field(None, ge=1, le=MAX_ID)


class ApiKeyIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clinic: str = Field(min_length=1, max_length=200)
    name: str = Field("dispatcher", max_length=200)


class AssignIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    username: str = Field(min_length=1, max_length=200)
    patient_id: int = Field(ge=1, le=MAX_ID)


class CreatedOut(_Out):
    id: int
    detail: str = ""
    api_key: str | None = Field(None, description="shown once")


class AuditOut(_Out):
    at: str
    actor: str
    role: str
    action: str
    patient_id: int | None = None
    visit_id: int | None = None
    detail: str


# ------------------------------------------------------------------------------ request body limit
class _BodyTooLarge(HTTPException):
    """Raised from ``receive`` once a body has more bytes than the limit (answered 413 by the app's
    HTTPException handler; FastAPI re-raises an HTTPException met while it reads the body)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


class BodyLimit:
    """Refuses request bodies over ``limit`` bytes: by their Content-Length before they are read,
    and by the bytes received for a body without one (chunked transfer encoding), which was
    otherwise read whole (to memory for JSON, to disk for files) before any handler or
    credential check ran."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        cl = dict(scope.get("headers") or ()).get(b"content-length")
        if cl is not None:
            text = cl.decode("latin-1")
            if not text.isdigit():
                await JSONResponse({"detail": "invalid Content-Length header"}, status_code=400)(scope, receive, send)
                return
            if int(text) > self.limit:
                await JSONResponse({"detail": f"request body of {text} bytes exceeds the limit of {self.limit} bytes"},
                                   status_code=413)(scope, receive, send)
                return
        received = 0
        started = False

        async def counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise _BodyTooLarge(self.limit)
            return message

        async def tracked(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, counted, tracked)
        except _BodyTooLarge as exc:  # read outside a route (no HTTPException handler there)
            if started:
                raise
            await JSONResponse({"detail": exc.detail}, status_code=413)(scope, receive, send)


class NoStore:
    """``Cache-Control: no-store`` on every ``/api/`` answer without its own: they carry patient
    records, reports and files, which a browser (a clinic's shared phone) otherwise kept in its
    cache (the viewer's pages already said no-store)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not str(scope.get("path", "")).startswith("/api/"):
            await self.app(scope, receive, send)
            return

        async def with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers") or [])
                if not any(k.lower() == b"cache-control" for k, _v in headers):
                    headers.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_header)


# ------------------------------------------------------------------------------ app factory
def create_app(settings: Settings | None = None, service: Service | None = None) -> FastAPI:
    """Build the app (creates/migrates the database and the key file when needed)."""
    svc = service or Service(settings or Settings())
    limit = svc.settings.max_upload_bytes
    # /docs and /redoc only when asked for (Settings.api_docs: their pages load script from a CDN)
    docs = svc.settings.api_docs
    app = FastAPI(title="kinegait tele-rehabilitation server", version=__version__,
                  description="Encrypted gait visits, permission management and research aggregates.",
                  docs_url="/docs" if docs else None, redoc_url="/redoc" if docs else None)
    app.state.service = svc
    app.add_middleware(BodyLimit, limit=limit)
    app.add_middleware(NoStore)

    @app.exception_handler(ServiceError)
    async def _svc_error(request: Request, exc: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else {}
        body: dict[str, Any] = {"detail": exc.message}
        if exc.code:  # machine-readable: a client acts on the code, never on the message's words
            body["code"] = exc.code
            headers[ERROR_CODE_HEADER] = exc.code
        return JSONResponse(body, status_code=exc.status, headers=headers or None)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors()[:5]:
            loc = ".".join(str(x) for x in e.get("loc", ()))
            parts.append(f"{loc}: {e.get('msg')}")
        errors = [{"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg")), "type": str(e.get("type"))}
                  for e in exc.errors()[:20]]
        return JSONResponse({"detail": "invalid request: " + "; ".join(parts), "errors": errors}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return JSONResponse({"detail": str(exc.detail)}, status_code=exc.status_code)

    def client_of(request: Request) -> str:
        return request.client.host if request.client else ""

    def principal(request: Request, authorization: str | None = Header(None)) -> Principal:
        cred = None
        if authorization:
            scheme, _, value = authorization.partition(" ")
            if scheme.lower() != "bearer" or not value.strip():
                raise ServiceError(401, "Authorization must be 'Bearer <token or API key>'")
            cred = value.strip()
        elif request.method in ("GET", "HEAD"):
            cred = request.cookies.get(COOKIE)
        if not cred:
            raise ServiceError(401, "authentication required (Authorization: Bearer ...)")
        return svc.authenticate(cred)

    def people(who: Principal = Depends(principal)) -> Principal:
        if who.role not in ("admin", "clinician", "patient"):
            raise ServiceError(403, f"role {who.role} may not read patient records")
        return who

    def admin(who: Principal = Depends(principal)) -> Principal:
        if who.role != "admin":
            raise ServiceError(403, "admin role required")
        return who

    # -- public
    @app.get("/api/v1/health", tags=["meta"])
    def health() -> dict[str, str]:
        return {"status": "ok", "version": __version__}

    @app.get("/api/v1/transport-key", response_model=TransportKeyOut, tags=["meta"])
    def transport_key(request: Request, authorization: str | None = Header(None)) -> TransportKeyOut:
        from kinegait.server.crypto import SEAL_ALG, b64d, key_id

        clinic_id = None
        if authorization:  # public without; a dispatcher's key gets its clinic, to bind its boxes to
            who = principal(request, authorization)
            clinic_id = who.clinic_id if who.role == "dispatcher" else None
        pub = svc.transport_public  # once: a rotation in between gave a key and the kid of another
        return TransportKeyOut(alg=SEAL_ALG, public_key=pub, kid=key_id(b64d(pub)), clinic_id=clinic_id)

    @app.post("/api/v1/auth/token", response_model=TokenOut, tags=["auth"])
    def login(body: LoginIn, request: Request) -> TokenOut:
        token, expires, user = svc.login(body.username, body.password, client_of(request))
        return TokenOut(access_token=token, expires_at=expires.isoformat() + "Z", role=user.role)

    @app.post("/api/v1/auth/logout", tags=["auth"])
    def logout(authorization: str | None = Header(None), who: Principal = Depends(principal)) -> dict[str, str]:
        if authorization and who.kind == "user":
            svc.logout(authorization.partition(" ")[2].strip())
        return {"status": "logged out"}

    @app.get("/api/v1/me", response_model=MeOut, tags=["auth"])
    def me(who: Principal = Depends(principal)) -> MeOut:
        return MeOut(kind=who.kind, role=who.role, name=who.name, clinic_id=who.clinic_id, patient_id=who.patient_id)

    # -- uploads
    # The metadata field holds the whole report: Starlette's 1 MiB per text field refused the
    # report of a long recording (a 10-minute walk's is about that size) inside the body limit.
    @app.post("/api/v1/visits", response_model=UploadOut, status_code=201, tags=["visits"],
              responses={200: {"model": UploadOut, "description": "already stored (idempotent)"}},
              form_limits={"max_part_size": limit})
    async def upload(request: Request, response: Response,
                     metadata: str = Form(..., description="JSON upload document (patient, visit, report ...)"),
                     files: list[UploadFile] = File(default=[], description="artifacts (report.html, C3D ...)"),
                     idempotency_key: str | None = Header(None, max_length=100),
                     who: Principal = Depends(principal)) -> UploadOut:
        if who.role != "dispatcher":
            raise ServiceError(403, "only a dispatcher API key may upload visits")
        try:
            meta = json.loads(metadata)
        except ValueError as exc:
            raise ServiceError(400, f"metadata is not valid JSON: {exc}") from None
        blobs: list[tuple[str, str, bytes]] = []
        total = len(metadata)
        for f in files:
            data = await f.read(svc.settings.max_artifact_bytes + 1)
            total += len(data)
            if len(data) > svc.settings.max_artifact_bytes or total > limit:
                raise ServiceError(413, f"artifact {f.filename!r} is larger than the limit of "
                                        f"{svc.settings.max_artifact_bytes} bytes")
            blobs.append((f.filename or "", f.content_type or "", data))
        from starlette.concurrency import run_in_threadpool

        out, created = await run_in_threadpool(svc.upload_visit, who, meta, blobs, idempotency_key,
                                               client_of(request))
        response.status_code = 201 if created else 200
        return UploadOut(**out)

    # -- patients & visits
    def visit_stats(s: Any, ids: list[int]) -> dict[int, tuple[int, str | None]]:
        """(number of visits, last visit date) per patient id, in one query."""
        if not ids:
            return {}
        rows = s.execute(select(Visit.patient_id, func.count(Visit.id), func.max(Visit.visit_date))
                         .where(Visit.patient_id.in_(ids)).group_by(Visit.patient_id)).all()
        return {r[0]: (r[1], r[2]) for r in rows}

    def patient_out(s: Any, p: Patient, detail: bool = False,
                    stats: dict[int, tuple[int, str | None]] | None = None,
                    personal: dict[str, Any] | None = None) -> dict[str, Any]:
        personal = svc.personal(p) if personal is None else personal
        n, last = (stats if stats is not None else visit_stats(s, [p.id])).get(p.id, (0, None))
        out = {"id": p.id, "code": p.code, "clinic_id": p.clinic_id, "name": personal.get("name"),
               "visits": n, "last_visit": last}
        if detail:
            out.update({k: personal.get(k) for k in ("date_of_birth", "mrn", "notes")})
        return out

    @app.get("/api/v1/patients", response_model=list[PatientOut], tags=["patients"])
    def list_patients(request: Request, who: Principal = Depends(people)) -> list[dict[str, Any]]:
        with svc.sessions() as s:
            ps = list(s.scalars(svc.visible_patients_query(who).order_by(Patient.id)))
            stats = visit_stats(s, [p.id for p in ps])
            # a record whose fields cannot be shown is listed without them (audited), not a 500 for all
            out = [patient_out(s, p, stats=stats, personal=svc.personal_or_none(s, who, p, client_of(request)) or {})
                   for p in ps]
            svc.audit(s, who, "patient.list", detail=f"{len(ps)} patients", client=client_of(request))
            s.commit()
        return sorted(out, key=lambda r: ((r["name"] or "").lower(), r["id"]))

    @app.get("/api/v1/patients/{patient_id}", response_model=PatientDetail, tags=["patients"])
    def get_patient(request: Request, patient_id: int = id_path(), who: Principal = Depends(people)) -> dict[str, Any]:
        with svc.sessions() as s:
            p = svc.get_patient(s, who, patient_id)
            out = patient_out(s, p, detail=True)
            svc.audit(s, who, "patient.read", patient_id=p.id, client=client_of(request))
            s.commit()
        return out

    @app.patch("/api/v1/patients/{patient_id}", response_model=PatientDetail, tags=["patients"])
    def patch_patient(request: Request, body: PersonalPatch, patient_id: int = id_path(),
                      who: Principal = Depends(people)) -> dict[str, Any]:
        if who.role not in ("admin", "clinician"):
            raise ServiceError(403, f"role {who.role} may not change patient records")
        changes = check_personal(body.model_dump(exclude_unset=True, exclude_none=True))
        with svc.sessions() as s:
            p = svc.get_patient(s, who, patient_id)
            fields = {**svc.personal(p), **changes}
            svc.set_personal(p, {k: fields[k] for k in PERSONAL_FIELDS if k in fields})
            svc.audit(s, who, "patient.update", patient_id=p.id, detail=",".join(sorted(changes)),
                      client=client_of(request))
            out = patient_out(s, p, detail=True)
            s.commit()
        return out

    def visit_out(v: Visit, detail: bool = False) -> dict[str, Any]:
        out = {k: getattr(v, k) for k in ("id", "patient_id", "trial", "label", "condition", "visit_date",
                                          "speed_m_per_s", "step_length_si_pct", "peak_swing_knee_L_deg",
                                          "peak_swing_knee_R_deg")}
        out["artifacts"] = [{"name": a.name, "media_type": artifact_media_type(a.name), "size": a.size,
                             "sha256": a.sha256} for a in v.artifacts]
        if detail:
            out.update(report=v.report, cycle_knee=v.cycle_knee, spec=v.spec, provenance=v.provenance or {})
        return out

    @app.get("/api/v1/patients/{patient_id}/visits", response_model=list[VisitOut], tags=["visits"])
    def list_visits(request: Request, patient_id: int = id_path(), who: Principal = Depends(people)) -> list[dict]:
        with svc.sessions() as s:
            p = svc.get_patient(s, who, patient_id)
            # The list needs neither the reports nor the artifact bytes.
            vs = list(s.scalars(select(Visit).where(Visit.patient_id == p.id).order_by(Visit.visit_date, Visit.id)
                                .options(defer(Visit.report), defer(Visit.cycle_knee), defer(Visit.spec),
                                         defer(Visit.provenance), selectinload(Visit.artifacts))))
            out = [visit_out(v) for v in vs]
            svc.audit(s, who, "visit.list", patient_id=p.id, client=client_of(request))
            s.commit()
        return out

    @app.get("/api/v1/patients/{patient_id}/progress", response_model=ProgressOut, tags=["visits"])
    def progress(request: Request, patient_id: int = id_path(), who: Principal = Depends(people)) -> dict[str, Any]:
        with svc.sessions() as s:
            p = svc.get_patient(s, who, patient_id)
            rows = s.execute(select(Visit.id, Visit.visit_date, Visit.label, Visit.speed_m_per_s,
                                    Visit.step_length_si_pct, Visit.peak_swing_knee_L_deg,
                                    Visit.peak_swing_knee_R_deg).where(Visit.patient_id == p.id)
                             .order_by(Visit.visit_date, Visit.id)).all()
            svc.audit(s, who, "patient.progress", patient_id=p.id, client=client_of(request))
            s.commit()
        keys = ("visit_id", "visit_date", "label", "speed_m_per_s", "step_length_si_pct", "peak_swing_knee_L_deg",
                "peak_swing_knee_R_deg")
        return {"patient_id": p.id, "series": [dict(zip(keys, r, strict=True)) for r in rows]}

    @app.get("/api/v1/visits/{visit_id}", response_model=VisitDetail, tags=["visits"])
    def get_visit(request: Request, visit_id: int = id_path(), who: Principal = Depends(people)) -> dict[str, Any]:
        with svc.sessions() as s:
            v = svc.get_visit(s, who, visit_id)
            out = visit_out(v, detail=True)
            svc.audit(s, who, "visit.read", patient_id=v.patient_id, visit_id=v.id, client=client_of(request))
            s.commit()
        return out

    @app.get("/api/v1/visits/{visit_id}/artifacts/{name}", tags=["visits"],
             responses={200: {"content": {"application/octet-stream": {}}, "description": "the file"}})
    def get_artifact(request: Request, visit_id: int = id_path(), name: str = Path(max_length=200),
                     who: Principal = Depends(people)) -> Response:
        with svc.sessions() as s:
            v = svc.get_visit(s, who, visit_id)
            a = s.scalar(select(ArtifactFile).where(ArtifactFile.visit_id == v.id, ArtifactFile.name == name))
            if a is None:
                raise ServiceError(404, f"visit {visit_id} has no artifact {name!r}")
            svc.audit(s, who, "artifact.read", patient_id=v.patient_id, visit_id=v.id, detail=name,
                      client=client_of(request))
            s.commit()
            # by the name, not the stored type: uploads before 2026-12 stored mimetypes' guesses
            # (chemical/x-chem3d for .c3d)
            return Response(a.data, media_type=artifact_media_type(a.name),
                            headers={"Content-Disposition": f'attachment; filename="{a.name}"',
                                     "X-Content-Type-Options": "nosniff",
                                     # an uploaded page or SVG opened in the browser all the same
                                     # runs no script on the viewer's origin
                                     "Content-Security-Policy": "sandbox"})

    # -- research (pseudonymous only)
    @app.get("/api/v1/research/cohort", tags=["research"])
    def research_cohort(who: Principal = Depends(principal)) -> dict[str, Any]:
        return {"groups": svc.cohort_aggregates(who), "min_group": svc.settings.research_min_group,
                "normative_knee": metrics.normative_knee_band()}

    @app.get("/api/v1/research/export", tags=["research"])
    def research_export(who: Principal = Depends(principal)) -> dict[str, Any]:
        return svc.research_export(who)

    # -- administration
    @app.post("/api/v1/admin/clinics", response_model=CreatedOut, status_code=201, tags=["admin"])
    def create_clinic(body: ClinicIn, who: Principal = Depends(admin)) -> CreatedOut:
        return CreatedOut(id=svc.create_clinic(body.name).id, detail=f"clinic {body.name}")

    @app.post("/api/v1/admin/users", response_model=CreatedOut, status_code=201, tags=["admin"])
    def create_user(body: UserIn, who: Principal = Depends(admin)) -> CreatedOut:
        u = svc.create_user(body.username, body.password, body.role, clinic=body.clinic, patient_id=body.patient_id,
                            who=who)
        return CreatedOut(id=u.id, detail=f"{u.role} {u.username}")

    @app.post("/api/v1/admin/api-keys", response_model=CreatedOut, status_code=201, tags=["admin"])
    def create_api_key(body: ApiKeyIn, who: Principal = Depends(admin)) -> CreatedOut:
        row, key = svc.create_api_key(body.clinic, body.name, who=who)
        return CreatedOut(id=row.id, detail=f"upload key for {body.clinic}", api_key=key)

    @app.post("/api/v1/admin/assignments", response_model=CreatedOut, status_code=201, tags=["admin"])
    def assign(body: AssignIn, who: Principal = Depends(admin)) -> CreatedOut:
        svc.assign(body.username, body.patient_id, who=who)
        return CreatedOut(id=body.patient_id, detail=f"patient {body.patient_id} assigned to {body.username}")

    @app.get("/api/v1/admin/audit", response_model=list[AuditOut], tags=["admin"])
    def audit_log(patient_id: int | None = None, limit: int = 200,
                  who: Principal = Depends(admin)) -> list[dict[str, Any]]:
        if not 1 <= limit <= 10000:
            raise ServiceError(400, "limit must be within 1..10000")
        with svc.sessions() as s:
            q = select(AuditLog).order_by(AuditLog.id.desc()).limit(limit)
            if patient_id is not None:
                if not 1 <= patient_id <= MAX_ID:
                    raise ServiceError(400, "patient_id out of range")
                q = q.where(AuditLog.patient_id == patient_id)
            return [{"at": a.at.isoformat(), "actor": a.actor, "role": a.role, "action": a.action,
                     "patient_id": a.patient_id, "visit_id": a.visit_id, "detail": a.detail}
                    for a in s.scalars(q)]

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            spec = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            # Our 422 answers carry a readable message plus the structured errors (see _validation).
            spec.setdefault("components", {}).setdefault("schemas", {})["HTTPValidationError"] = {
                "title": "HTTPValidationError", "type": "object", "required": ["detail"],
                "properties": {"detail": {"type": "string"}, "errors": {"type": "array", "items": {"type": "object"}}}}
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

    from kinegait.server.viewer import add_viewer

    add_viewer(app, svc, principal_from_cookie=lambda request: _cookie_principal(svc, request))
    return app


def _cookie_principal(svc: Service, request: Request) -> Principal | None:
    cred = request.cookies.get(COOKIE)
    if not cred:
        return None
    try:
        return svc.authenticate(cred)
    except ServiceError:
        return None
