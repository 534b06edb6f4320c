"""The console's HTTP side (FastAPI): the page, its JSON state, the images and the control requests.

- GET /                      the page (one static HTML + JS file, no external resources)
- GET /api/state             the feed's snapshot, the controllers, the rerun link
- GET /api/image/<kind>.png  residual map, DM command, long-exposure PSF (`images.KINDS`)
- POST /api/control          {service, action, controller, value, on} -> the service's ControlReply as JSON;
                             400 for a body that cannot make a ControlRequest (nothing sent), 403 for a request
                             from another site than the page (`cross_site`), 504 when no answer came
"""

from __future__ import annotations

import math
from importlib import resources
from typing import Any
from urllib.parse import urlsplit

from fastapi import FastAPI, Request
from fastapi.responses import HTMLResponse, JSONResponse, Response
from starlette.concurrency import run_in_threadpool

from po4ao.common.transport.keys import SERVICES

from .feed import Feed, finite
from .images import KINDS, Images

FIELDS = {"service": str, "action": str, "controller": str, "value": float, "on": bool}
"""The JSON body of POST /api/control: a ControlRequest's fields and their types."""


class BadRequest(ValueError):
    """A POST /api/control body that cannot make a ControlRequest: `reason` as the protocol names it."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason


def parse_control(body: Any) -> dict[str, Any]:
    """The ControlRequest fields of a POST body (defaults filled in), or BadRequest ('type', 'field',
    'service') saying what is wrong."""
    if not isinstance(body, dict):
        raise BadRequest("type", f"the body must be a JSON object, got {type(body).__name__}")
    extra = sorted(set(body) - set(FIELDS))
    if extra:
        raise BadRequest("field", f"unknown field {extra[0]!r} (fields: {', '.join(FIELDS)})")
    out: dict[str, Any] = {"controller": "", "value": 0.0, "on": False}
    for name, kind in FIELDS.items():
        if name not in body:
            if name in ("service", "action"):
                raise BadRequest("field", f"missing field {name!r}")
            continue
        v = body[name]
        if kind is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise BadRequest("type", f"{name}: expected a finite number, got {v!r}")
            v = float(v)
        elif not isinstance(v, kind):
            raise BadRequest("type", f"{name}: expected {kind.__name__}, got {type(v).__name__} {v!r}")
        out[name] = v
    if out["service"] not in SERVICES:
        raise BadRequest("service", f"unknown service {out['service']!r} (one of {', '.join(SERVICES)})")
    if not out["action"]:
        raise BadRequest("field", "action is empty")
    return out


def cross_site(headers: Any) -> str | None:
    """Why a POST /api/control may not come from the console's own page (None: it may). Another
    site open in the operator's browser can send a form or a no-cors fetch to 127.0.0.1: such a
    request has another Origin than the Host it is sent to, or a body type other than JSON (the
    page's fetch sends application/json, which no cross-site request can without CORS, never granted)."""
    kind = headers.get("content-type", "").split(";")[0].strip().lower()
    if kind != "application/json":
        return f"the body must be sent as application/json, not {kind or 'untyped'}"
    origin = headers.get("origin")
    if origin is not None and urlsplit(origin).netloc.lower() != headers.get("host", "").lower():
        return f"a request from another site ({origin}) is not the console's page"
    return None


def reply_dict(reply: Any) -> dict[str, Any]:
    """A ControlReply as the JSON the page shows."""
    return finite({"service": reply.service, "action": reply.action, "accepted": bool(reply.accepted),
                   "reason": reply.reason, "message": reply.message, "effective": reply.effective,
                   "state": dict(reply.state)})


def refusal(service: str, action: str, reason: str, message: str) -> dict[str, Any]:
    """A reply of the console's own (the request never reached a service): the same shape."""
    return {"service": service, "action": action, "accepted": False, "reason": reason, "message": message,
            "effective": "", "state": {}}


def make_app(feed: Feed, images: Images, control: Any, *, controllers: tuple[str, ...], rerun_url: str = "",
             timeout_s: float = 2.0) -> FastAPI:
    """The console's FastAPI app. `control.request(service, action, controller=, value=, on=, timeout_s=)`
    returns the ControlReply, or None when no answer came (ControlClient)."""
    app = FastAPI(title="po4ao console", docs_url=None, redoc_url=None, openapi_url=None)
    page = resources.files("po4ao.console").joinpath("static/index.html").read_text()

    @app.get("/", response_class=HTMLResponse)
    def index() -> str:
        return page

    @app.get("/api/state")
    def state() -> dict[str, Any]:
        snap = feed.snapshot()
        snap.update(controllers=list(controllers), rerun_url=rerun_url)
        return snap

    @app.get("/api/image/{kind}.png")
    def image(kind: str) -> Response:
        if kind not in KINDS:
            return JSONResponse({"error": f"unknown image {kind!r} (one of {', '.join(KINDS)})"}, status_code=404)
        png = images.png(kind)
        if png is None:
            return JSONResponse({"error": f"no {kind} image yet"}, status_code=404)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    @app.post("/api/control")
    async def post_control(request: Request) -> JSONResponse:
        refused = cross_site(request.headers)
        if refused is not None:
            return JSONResponse(refusal("", "", "untrusted", refused), status_code=403)
        try:
            body = await request.json()
        except ValueError:
            return JSONResponse(refusal("", "", "type", "the body is not JSON"), status_code=400)
        try:
            req = parse_control(body)
        except BadRequest as exc:
            b = body if isinstance(body, dict) else {}
            answer = refusal(str(b.get("service", "")), str(b.get("action", "")), exc.reason, str(exc))
            return JSONResponse(answer, status_code=400)
        service, action = req.pop("service"), req.pop("action")
        reply = await run_in_threadpool(control.request, service, action, timeout_s=timeout_s, **req)
        if reply is None:
            answer = refusal(service, action, "timeout", f"no answer from the {service} within {timeout_s:g} s "
                                                         f"(is it running on loop {feed.keys.loop_name!r}?)")
            feed.set_reply(service, answer, answer=True)
            return JSONResponse(answer, status_code=504)
        answer = reply_dict(reply)
        feed.set_reply(service, answer, answer=True)
        return JSONResponse(answer)

    return app


__all__ = ["FIELDS", "BadRequest", "cross_site", "make_app", "parse_control", "refusal", "reply_dict"]
