"""The clinician's web viewer: server-rendered, mobile-first HTML pages with inline SVG charts.

No JavaScript framework and no CDN: pages are plain HTML styled by ``static/viewer.css`` shipped
in the package, so the viewer works offline and on small phones. Access rules are the API's
(:class:`kinegait.server.service.Service`); a patient outside the user's reach answers 404.
"""

from __future__ import annotations

import html
import math
from collections.abc import Callable
from pathlib import Path as FsPath
from typing import Any
from urllib.parse import quote, urlsplit

from fastapi import FastAPI, Form, Path, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from kinegait.server import metrics
from kinegait.server.models import Visit
from kinegait.server.service import Principal, Service, ServiceError
from sqlalchemy import func, select
from sqlalchemy.orm import defer

STATIC = FsPath(__file__).resolve().parent / "static"
COOKIE = "kg_session"
_ROLE_OK = ("admin", "clinician", "patient")
COLORS = {"L": "#c62828", "R": "#2e7d32"}


def esc(x: Any) -> str:
    return html.escape("" if x is None else str(x))


def fmt(x: Any, nd: int = 2, unit: str = "") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "&ndash;"
    if isinstance(x, int | float):
        return f"{x:.{nd}f}{unit}"
    return esc(x)


def page(title: str, body: str, who: Principal | None = None, status: int = 200) -> HTMLResponse:
    nav = ""
    if who is not None:
        nav = (f'<nav><a href="/app/patients">Patients</a><span class="who">{esc(who.name)} ({esc(who.role)})</span>'
               '<form method="post" action="/app/logout"><button type="submit" id="logout">Log out</button></form></nav>')
    doc = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(title)} · kinegait</title>
<link rel="stylesheet" href="/static/viewer.css">
</head><body>
<header><a class="brand" href="/app/patients">kinegait</a>{nav}</header>
<main>
<h1>{esc(title)}</h1>
{body}
</main></body></html>"""
    return HTMLResponse(doc, status_code=status, headers={"Cache-Control": "no-store",
                                                          "Content-Security-Policy": "default-src 'self'; "
                                                          "style-src 'self'; img-src 'self' data:",
                                                          "X-Frame-Options": "DENY"})


# ------------------------------------------------------------------------------ SVG charts
def line_chart(points: list[tuple[str, float | None]], title: str, unit: str, chart_id: str,
               ref: float | None = None) -> str:
    """A small responsive line chart of one measure per visit (x = visit order)."""
    w, h, ml, mr, mt, mb = 320, 160, 40, 24, 22, 30
    vals = [v for _, v in points if v is not None]
    if not vals:
        return f'<figure class="chart" id="{chart_id}"><figcaption>{esc(title)}</figcaption><p>no data</p></figure>'
    lo, hi = min(vals + ([ref] if ref is not None else [])), max(vals + ([ref] if ref is not None else []))
    if hi - lo < 1e-9:
        lo, hi = lo - 1, hi + 1
    pad = (hi - lo) * 0.1
    lo, hi = lo - pad, hi + pad
    n = len(points)

    def xy(i: int, v: float) -> tuple[float, float]:
        x = ml + (w - ml - mr) * (0.5 if n == 1 else i / (n - 1))
        y = mt + (h - mt - mb) * (1 - (v - lo) / (hi - lo))
        return x, y

    parts = [f'<svg viewBox="0 0 {w} {h}" role="img" aria-label="{esc(title)}">',
             f'<line x1="{ml}" y1="{h - mb}" x2="{w - mr}" y2="{h - mb}" class="axis"/>',
             f'<line x1="{ml}" y1="{mt}" x2="{ml}" y2="{h - mb}" class="axis"/>',
             f'<text x="{ml - 4}" y="{mt + 4}" class="tick" text-anchor="end">{hi:.2g}</text>',
             f'<text x="{ml - 4}" y="{h - mb}" class="tick" text-anchor="end">{lo:.2g}</text>']
    if ref is not None:
        _, yr = xy(0, ref)
        parts.append(f'<line x1="{ml}" y1="{yr:.1f}" x2="{w - mr}" y2="{yr:.1f}" class="ref"/>')
    seg = [xy(i, v) for i, (_, v) in enumerate(points) if v is not None]
    parts.append('<polyline class="series" fill="none" points="' + " ".join(f"{x:.1f},{y:.1f}" for x, y in seg) + '"/>')
    for i, (lab, v) in enumerate(points):
        x, _ = xy(i, 0.0 if v is None else v)
        if v is not None:
            _, y = xy(i, v)
            parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3.5" class="pt"><title>{esc(lab)}: {v:.3g} {esc(unit)}'
                         '</title></circle>')
        parts.append(f'<text x="{x:.1f}" y="{h - mb + 14}" class="tick" text-anchor="middle">{esc(lab[:10])}</text>')
    parts.append("</svg>")
    return f'<figure class="chart" id="{chart_id}"><figcaption>{esc(title)} ({esc(unit)})</figcaption>{"".join(parts)}</figure>'


def knee_chart(cycle: dict[str, Any] | None, toe_off: dict[str, float]) -> str:
    """Knee flexion over the gait cycle: normative mean ± 1 SD band, L (red) and R (green) means."""
    w, h, ml, mr, mt, mb = 340, 220, 36, 16, 12, 30
    lo, hi = -10.0, 80.0
    norm = metrics.normative_knee_band()

    def x(p: float) -> float:
        return ml + (w - ml - mr) * p / 100.0

    def y(v: float) -> float:
        return mt + (h - mt - mb) * (1 - (v - lo) / (hi - lo))

    pct = norm["pct"]
    upper = [f"{x(p):.1f},{y(m + s):.1f}" for p, m, s in zip(pct, norm["mean"], norm["sd"], strict=True)]
    lower = [f"{x(p):.1f},{y(m - s):.1f}" for p, m, s in zip(pct, norm["mean"], norm["sd"], strict=True)]
    parts = [f'<svg viewBox="0 0 {w} {h}" role="img" aria-label="knee flexion over the gait cycle">',
             f'<polygon class="band" points="{" ".join(upper + lower[::-1])}"/>']
    for v in (0, 20, 40, 60):
        parts.append(f'<line x1="{ml}" y1="{y(v):.1f}" x2="{w - mr}" y2="{y(v):.1f}" class="grid"/>'
                     f'<text x="{ml - 4}" y="{y(v) + 3:.1f}" class="tick" text-anchor="end">{v}</text>')
    for p in (0, 25, 50, 75, 100):
        parts.append(f'<text x="{x(p):.1f}" y="{h - mb + 14}" class="tick" text-anchor="middle">{p}%</text>')
    for side in ("L", "R"):
        block = (cycle or {}).get(side) or {}
        mean = block.get("mean") or []
        runs: list[list[str]] = [[]]
        for i, v in enumerate(mean):
            if v is None:
                runs.append([])
            else:
                runs[-1].append(f"{x(i * 100 / (len(mean) - 1)):.1f},{y(max(lo, min(hi, v))):.1f}")
        for r in runs:
            if len(r) > 1:
                parts.append(f'<polyline class="knee knee-{side}" fill="none" stroke="{COLORS[side]}" '
                             f'points="{" ".join(r)}"/>')
        if side in toe_off and mean:
            parts.append(f'<line x1="{x(toe_off[side]):.1f}" y1="{mt}" x2="{x(toe_off[side]):.1f}" y2="{h - mb}" '
                         f'class="toeoff" stroke="{COLORS[side]}"/>')
    parts.append("</svg>")
    legend = ('<p class="legend"><span class="sw L"></span>Left <span class="sw R"></span>Right '
              '<span class="sw band"></span>normative mean ± 1 SD (approximate) · dashed: toe off</p>')
    n = {s: ((cycle or {}).get(s) or {}).get("n", 0) for s in ("L", "R")}
    return (f'<figure class="chart wide" id="knee-chart"><figcaption>Knee flexion over the gait cycle (deg; '
            f'strides L {n["L"]}, R {n["R"]})</figcaption>{"".join(parts)}{legend}</figure>')


# ------------------------------------------------------------------------------ tables
_ST_ROWS = [("step_length_m", "Step length", "m", 3), ("stride_length_m", "Stride length", "m", 3),
            ("stride_time_s", "Stride time", "s", 3), ("stance_pct", "Stance", "%", 1),
            ("swing_pct", "Swing", "%", 1), ("double_support_pct", "Double support", "%", 1)]


def _stat(d: Any) -> tuple[float | None, float | None, int]:
    if not isinstance(d, dict):
        return None, None, 0
    return d.get("mean"), d.get("sd"), int(d.get("n") or 0)


def _side_stats_from_strides(report: dict[str, Any], key: str, side: str) -> tuple[float | None, float | None, int]:
    src = report.get("steps") if key == "step_length_m" else report.get("strides")
    field = {"step_length_m": "length_m", "stride_length_m": "length_m", "stride_time_s": "duration_s"}.get(key, key)
    vals = [r.get(field) for r in src or [] if r.get("side") == side and isinstance(r.get(field), int | float)]
    if not vals:
        return None, None, 0
    m = sum(vals) / len(vals)
    sd = (sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) ** 0.5 if len(vals) > 1 else None
    return m, sd, len(vals)


def spatiotemporal_table(report: dict[str, Any]) -> str:
    summary = report.get("summary") or {}
    per = summary.get("per_side") or {}
    si_given = summary.get("symmetry_index_pct") or {}
    rows = [f'<tr><th scope="row">Walking speed</th><td colspan="3">{fmt(summary.get("speed_m_per_s"), 2, " m/s")}</td></tr>',
            f'<tr><th scope="row">Cadence</th><td colspan="3">{fmt(summary.get("cadence_steps_per_min"), 1, " steps/min")}'
            "</td></tr>"]
    for key, label, unit, nd in _ST_ROWS:
        cells = {}
        for side in ("L", "R"):
            m, sd, n = _stat((per.get(key) or {}).get(side))
            if m is None:
                m, sd, n = _side_stats_from_strides(report, key, side)
            cells[side] = (m, sd, n)
        si = si_given.get(key)
        if si is None:
            si = metrics.symmetry_index(cells["L"][0], cells["R"][0])
        overall = _stat(summary.get(key))[0]
        if cells["L"][0] is None and cells["R"][0] is None and overall is None:
            continue

        def cell(c: tuple[float | None, float | None, int], unit: str = unit, nd: int = nd) -> str:
            m, sd, n = c
            return f"{fmt(m, nd)}{' ± ' + fmt(sd, nd) if sd is not None else ''} <small>(n={n})</small>" if m is not None \
                else "&ndash;"

        rows.append(f'<tr><th scope="row">{label} ({unit})</th><td>{cell(cells["L"])}</td><td>{cell(cells["R"])}</td>'
                    f'<td>{fmt(si, 1, " %")}</td></tr>')
    return ('<table class="st" id="st-table"><thead><tr><th>Measure</th><th>Left</th><th>Right</th>'
            '<th title="SI = (R - L) / (0.5 (R + L)) x 100 (Robinson 1987)">Symmetry</th></tr></thead><tbody>'
            + "".join(rows) + "</tbody></table>")


def events_table(report: dict[str, Any]) -> str:
    evs = sorted(report.get("events") or [], key=lambda e: e.get("time_s", 0))
    if not evs:
        return "<p>No gait events.</p>"
    body = "".join(f'<tr><td>{fmt(e.get("time_s"), 3)}</td><td class="side-{esc(e.get("side"))}">{esc(e.get("side"))}'
                   f'</td><td>{esc(str(e.get("kind", "")).replace("_", " "))}</td></tr>' for e in evs)
    return ('<table id="events-table"><thead><tr><th>Time (s)</th><th>Side</th><th>Event</th></tr></thead><tbody>'
            + body + "</tbody></table>")


def same_origin(origin: str | None, *hosts: str | None, fetch_site: str | None = None) -> bool:
    """False for a form posted from another site. A browser says so itself in ``Sec-Fetch-Site``
    (``fetch_site``: ``same-origin`` or ``none`` is ours; ``cross-site`` / ``same-site`` is not),
    which holds behind any reverse proxy and under ``Referrer-Policy: no-referrer`` (where a
    same-origin POST carries ``Origin: null``). Without it (older browsers) the ``Origin`` header's
    host name must be one of ``hosts`` (``Host``, and behind a proxy ``X-Forwarded-Host``; ports
    are not compared, proxies drop or rewrite them), and ``null`` is refused. Without either header
    (a non-browser client) nothing is refused. A page elsewhere can set none of these headers."""
    if fetch_site:
        return fetch_site.strip().lower() in ("same-origin", "none")
    if not origin:
        return True
    if origin == "null":
        return False

    def name(netloc: str) -> str:
        return urlsplit(f"//{netloc.strip()}").hostname or ""

    names = {name(h.split(",")[0]) for h in hosts if h}
    return not names or (urlsplit(origin).hostname or "") in names


# ------------------------------------------------------------------------------ routes
def add_viewer(app: FastAPI, svc: Service, principal_from_cookie: Callable[[Request], Principal | None]) -> None:
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    def need_login(request: Request) -> Response:
        return RedirectResponse(f"/app/login?next={quote(request.url.path)}", status_code=303)

    def who_or_none(request: Request) -> Principal | None:
        who = principal_from_cookie(request)
        return who if who is not None and who.kind == "user" else None

    def forbidden(who: Principal) -> HTMLResponse:
        return page("Not available", f"<p>The viewer is for clinicians, patients and admins; role "
                                     f"<b>{esc(who.role)}</b> has no access.</p>", who, 403)

    def not_found(who: Principal, what: str) -> HTMLResponse:
        return page("Not found", f'<p class="error" id="not-found">{esc(what)} was not found or is not accessible '
                                 'to you.</p><p><a href="/app/patients">Back to the patient list</a></p>', who, 404)

    @app.get("/", include_in_schema=False)
    def root() -> Response:
        return RedirectResponse("/app/patients", status_code=303)

    # The viewer's address as `kinegait serve` prints it: the patient list when signed in, else
    # the log-in form (both were a 404 before).
    @app.get("/app", include_in_schema=False)
    @app.get("/app/", include_in_schema=False)
    def app_home(request: Request) -> Response:
        if who_or_none(request) is None:
            return RedirectResponse("/app/login", status_code=303)
        return RedirectResponse("/app/patients", status_code=303)

    @app.get("/app/login", include_in_schema=False)
    def login_page(next: str = "/app/patients") -> HTMLResponse:
        # No error text from the address: /app/login?error=... showed any text a link carried
        # as the server's message (content spoofing on the log-in page).
        return login_form(next=next)

    def login_form(next: str = "/app/patients", error: str = "") -> HTMLResponse:
        target = next if next.startswith("/app/") else "/app/patients"
        err = f'<p class="error" id="login-error">{esc(error)}</p>' if error else ""
        body = f"""{err}<form method="post" action="/app/login" class="login">
<input type="hidden" name="next" value="{esc(target)}">
<label>Username <input name="username" id="username" autocomplete="username" required></label>
<label>Password <input name="password" id="password" type="password" autocomplete="current-password" required></label>
<button type="submit" id="login">Log in</button></form>"""
        return page("Log in", body, status=401 if error else 200)

    def cross_site(request: Request) -> HTMLResponse | None:
        """A refusal for a form posted from another site (:func:`same_origin`), else None: a page
        elsewhere could log the browser in to the sender's account, or out."""
        if not same_origin(request.headers.get("origin"), request.headers.get("host"),
                           request.headers.get("x-forwarded-host"), fetch_site=request.headers.get("sec-fetch-site")):
            return page("Not accepted", '<p class="error" id="cross-site">This form was sent from another site and '
                                        'was not accepted. <a href="/app/login">Log in here</a>.</p>', None, 403)
        return None

    @app.post("/app/login", include_in_schema=False)
    def login_submit(request: Request, username: str = Form(""), password: str = Form(""),
                     next: str = Form("/app/patients")) -> Response:
        refused = cross_site(request)
        if refused is not None:
            return refused
        try:
            token, _exp, _u = svc.login(username, password, request.client.host if request.client else "")
        except ServiceError as exc:
            return login_form(next=next, error="Wrong username or password." if exc.status == 401 else exc.message)
        target = next if next.startswith("/app/") else "/app/patients"
        resp = RedirectResponse(target, status_code=303)
        resp.set_cookie(COOKIE, token, httponly=True, samesite="strict", secure=svc.settings.secure_cookies,
                        max_age=int(svc.settings.token_ttl_s), path="/")
        return resp

    @app.post("/app/logout", include_in_schema=False)
    def logout(request: Request) -> Response:
        refused = cross_site(request)
        if refused is not None:
            return refused
        tok = request.cookies.get(COOKIE)
        if tok:
            svc.logout(tok)
        resp = RedirectResponse("/app/login", status_code=303)
        resp.delete_cookie(COOKIE, path="/")
        return resp

    @app.get("/app/patients", include_in_schema=False)
    def patients(request: Request) -> Response:
        who = who_or_none(request)
        if who is None:
            return need_login(request)
        if who.role not in _ROLE_OK:
            return forbidden(who)
        with svc.sessions() as s:
            ps = list(s.scalars(svc.visible_patients_query(who)))
            stats = {r[0]: (r[1], r[2]) for r in s.execute(
                select(Visit.patient_id, func.count(Visit.id), func.max(Visit.visit_date))
                .where(Visit.patient_id.in_([p.id for p in ps])).group_by(Visit.patient_id))} if ps else {}
            client = request.client.host if request.client else ""
            rows = [((svc.personal_or_none(s, who, p, client) or {}).get("name") or p.code, p,
                     *stats.get(p.id, (0, None))) for p in ps]
            svc.audit(s, who, "patient.list", detail=f"viewer, {len(ps)} patients",
                      client=request.client.host if request.client else "")
            s.commit()
        rows.sort(key=lambda r: (r[0].lower(), r[1].id))
        items = "".join(f'<li><a class="patient" href="/app/patients/{p.id}"><span class="name">{esc(name)}</span>'
                        f'<span class="meta">{esc(p.code)} · {n} visit{"s" if n != 1 else ""}'
                        f'{" · last " + esc(last) if last else ""}</span></a></li>' for name, p, n, last in rows)
        body = f'<ul class="cards" id="patient-list">{items}</ul>' if rows else "<p>No patients yet.</p>"
        return page("Patients", body, who)

    @app.get("/app/patients/{patient_id}", include_in_schema=False)
    def patient_page(request: Request, patient_id: int = Path(ge=1, le=2**31 - 1)) -> Response:
        who = who_or_none(request)
        if who is None:
            return need_login(request)
        if who.role not in _ROLE_OK:
            return forbidden(who)
        with svc.sessions() as s:
            try:
                p = svc.get_patient(s, who, patient_id)
            except ServiceError:
                return not_found(who, f"Patient {patient_id}")
            info = svc.personal(p)
            visits = list(s.scalars(select(Visit).where(Visit.patient_id == p.id).order_by(Visit.visit_date, Visit.id)
                                    .options(defer(Visit.report), defer(Visit.cycle_knee), defer(Visit.spec),
                                             defer(Visit.provenance))))
            svc.audit(s, who, "patient.read", patient_id=p.id, detail="viewer",
                      client=request.client.host if request.client else "")
            s.commit()
            vrows = [(v.id, v.visit_date, v.label, v.condition, v.speed_m_per_s, v.step_length_si_pct,
                      v.peak_swing_knee_L_deg, v.peak_swing_knee_R_deg) for v in visits]
        dl = "".join(f"<dt>{label}</dt><dd>{esc(info.get(k)) or '&ndash;'}</dd>" for k, label in
                     (("date_of_birth", "Date of birth"), ("mrn", "Medical record number"), ("notes", "Notes")))
        lab = [(r[2] or r[1]) for r in vrows]
        charts = (line_chart(list(zip(lab, [r[4] for r in vrows], strict=True)), "Walking speed", "m/s", "chart-speed")
                  + line_chart(list(zip(lab, [r[5] for r in vrows], strict=True)), "Step-length symmetry index", "%",
                               "chart-symmetry", ref=0.0)
                  + line_chart(list(zip(lab, [_mean2(r[6], r[7]) for r in vrows], strict=True)),
                               "Peak swing knee flexion (mean of L, R)", "deg", "chart-knee"))
        vlist = "".join(f'<li><a class="visit" href="/app/visits/{r[0]}"><span class="name">{esc(r[1])} '
                        f'{esc(r[2])}</span><span class="meta">{esc(r[3])} · {fmt(r[4], 2, " m/s")}</span></a></li>'
                        for r in reversed(vrows))
        body = (f'<p class="code">Code {esc(p.code)}</p><dl class="personal">{dl}</dl>'
                f'<h2>Progress</h2><div class="charts">{charts}</div>'
                f'<h2>Visits</h2><ul class="cards" id="visit-list">{vlist or "<li>No visits.</li>"}</ul>')
        return page(info.get("name") or p.code, body, who)

    @app.get("/app/visits/{visit_id}", include_in_schema=False)
    def visit_page(request: Request, visit_id: int = Path(ge=1, le=2**31 - 1)) -> Response:
        who = who_or_none(request)
        if who is None:
            return need_login(request)
        if who.role not in _ROLE_OK:
            return forbidden(who)
        with svc.sessions() as s:
            try:
                v = svc.get_visit(s, who, visit_id)
            except ServiceError:
                return not_found(who, f"Visit {visit_id}")
            p = v.patient
            name = svc.personal(p).get("name") or p.code
            report, cycle = v.report, v.cycle_knee
            arts = [(a.name, a.size) for a in v.artifacts]
            head = (v.visit_date, v.label, v.condition, v.trial, p.id)
            svc.audit(s, who, "visit.read", patient_id=p.id, visit_id=v.id, detail="viewer",
                      client=request.client.host if request.client else "")
            s.commit()
        toe = {side: metrics.stance_pct(report, side) for side in ("L", "R")}
        downloads = "".join(f'<li><a class="download" href="/api/v1/visits/{visit_id}/artifacts/{quote(n)}" download>'
                            f'{esc(n)}</a> <small>{_size(sz)}</small></li>' for n, sz in arts)
        q = report.get("quality") or {}
        notes = "".join(f"<li>{esc(n)}</li>" for n in q.get("notes") or [])
        body = (f'<p><a href="/app/patients/{head[4]}">← {esc(name)}</a></p>'
                f'<p class="meta">{esc(head[0])} · {esc(head[1])} · {esc(head[2])} · trial {esc(head[3])}</p>'
                f"{knee_chart(cycle, toe)}"
                f"<h2>Spatio-temporal parameters</h2>{spatiotemporal_table(report)}"
                f"<h2>Gait events</h2>{events_table(report)}"
                f'<h2>Downloads</h2><ul id="downloads">{downloads or "<li>No files.</li>"}</ul>'
                + (f"<h2>Quality notes</h2><ul>{notes}</ul>" if notes else ""))
        return page(f"Visit {head[0]}", body, who)


def _size(n: int) -> str:
    return f"{n} B" if n < 1024 else f"{n / 1024:.1f} kB" if n < 1024**2 else f"{n / 1024**2:.1f} MB"


def _mean2(a: float | None, b: float | None) -> float | None:
    vals = [v for v in (a, b) if v is not None]
    return sum(vals) / len(vals) if vals else None
