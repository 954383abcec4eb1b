"""The inspector's HTTP service: FastAPI app factory.

``create_app(state)`` returns an app serving

- the JSON API under ``/api`` (OpenAPI at ``/docs``), one router per resource: sessions, frames,
  features, estimates, predict, models (+ jobs), filter, evaluation points, the shared cutoff;
- the web page at ``/`` (``static/``) and plotly.js at ``/vendor/plotly.min.js`` (from the
  installed plotly package; nothing is loaded from the internet).

Errors: unknown ids give 404, paths outside the session folders 403, invalid requests 422 with a
message naming the field, bodies above ``max_body_bytes`` 413, an estimate asked of a model on
features made otherwise than its training features 409 (the note and both settings).
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from app.model_match import ModelMismatchError
from app.server import limits, schemas
from app.server.deps import StateDep
from app.server.limits import BUILD_WAIT_S, MAX_BODY_BYTES, BodySizeLimit
from app.server.routers import (
    checks,
    crop_sweep,
    cutoff,
    estimate,
    features,
    frames,
    models,
    points,
    predict,
    sessions,
    tune,
    view,
)
from app.server.routers import filter as filter_router
from app.server.static_files import plotly_js_path, static_dir
from app.state import ForbiddenPathError, InspectorState, ModelNotReadyError, UnknownIdError
from app.viewer.page_link import ViewUnavailableError
from rainfall_core import __version__
from rainfall_core.errors import RainfallError

#: Seconds a client is told to wait before asking again while the model is being prepared.
STARTUP_RETRY_AFTER_S = 2

#: Most problems one 422 message lists (10,000 rows of booleans are 90,000 problems).
MAX_LISTED_PROBLEMS = 10


def _readable(exc: RequestValidationError) -> str:
    """One line per problem: ``body.depth: Input should be less than or equal to 5`` (the first
    ``MAX_LISTED_PROBLEMS``, then how many more)."""
    errors = exc.errors()
    parts = []
    for err in errors[:MAX_LISTED_PROBLEMS]:
        loc = ".".join(str(x) for x in err.get("loc", ()) if x != "body") or "body"
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        parts.append(f"{loc}: {msg}")
    if len(errors) > MAX_LISTED_PROBLEMS:
        parts.append(f"and {len(errors) - MAX_LISTED_PROBLEMS} more problems")
    return "; ".join(parts)


def _answer_with(status_code: int):
    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(status_code=status_code, content={"detail": str(exc)})

    return handler


def create_app(state: InspectorState, *, viser_port: int | None = None,
               max_body_bytes: int = MAX_BODY_BYTES, build_wait_s: float = BUILD_WAIT_S,
               startup=None, viewer=None) -> FastAPI:
    """The FastAPI app over ``state``; ``viser_port`` is where the page finds the 3D view; a request
    needing a feature build waits ``build_wait_s`` for it, then is answered 202 (ask again).

    ``startup``: the :class:`app.startup.Startup` preparing the model in the background (``rainfall
    serve``); while it runs, requests needing the active model answer 503 with its progress.
    ``viewer``: the :class:`app.viewer.InspectorViewer` whose time ``/api/view`` reads and moves."""
    from app.startup import finished_startup

    startup = startup if startup is not None else finished_startup()
    app = FastAPI(title="lidar-rainfall inspector", version=__version__,
                  description="Rain noise, mixture-of-experts posteriors, training and the uncertainty filter.")
    app.state.inspector = state
    app.state.viser_port = viser_port
    app.state.build_wait_s = build_wait_s
    app.state.startup = startup
    app.state.viewer = viewer

    # Starlette picks the handler of the most specific class, so the subclasses come first here
    # only for the reader: every user-facing error gets its status and its own message.
    # ViewUnavailableError: the 3D views' process is not answering (stopped, or too busy).
    for exc_type, status_code in ((UnknownIdError, 404), (ForbiddenPathError, 403), (ViewUnavailableError, 503),
                                  (RainfallError, 422)):
        app.add_exception_handler(exc_type, _answer_with(status_code))

    @app.exception_handler(ModelMismatchError)
    async def _mismatch(request: Request, exc: ModelMismatchError) -> JSONResponse:
        # 409: the request is fine, but the model and the features disagree: the note and both settings
        return JSONResponse(status_code=409, content={"detail": str(exc), **exc.report.as_dict()})

    @app.exception_handler(ModelNotReadyError)
    async def _not_ready(request: Request, exc: ModelNotReadyError) -> JSONResponse:
        if startup.status != "running":  # nothing is coming: the plain 404 (or why start-up failed)
            detail = str(exc) if startup.error is None else f"{exc}: start-up failed: {startup.error}"
            return JSONResponse(status_code=404, content={"detail": detail})
        return JSONResponse(status_code=503, headers={"Retry-After": str(STARTUP_RETRY_AFTER_S)},
                            content={"detail": f"the model is being prepared: {startup.describe()}",
                                     "starting": True, "startup": startup.snapshot(),
                                     "retry_after_s": STARTUP_RETRY_AFTER_S})

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": _readable(exc)})

    for module in (sessions, checks, crop_sweep, frames, features, estimate, predict, models, tune, filter_router,
                   points, view, cutoff):
        app.include_router(module.router)

    @app.get("/api/health", tags=["service"], summary="Liveness (503 when a live thread has died)")
    def health(request: Request):
        live = getattr(request.app.state, "live", None)
        if live is not None:  # serve --live: a dead receiver or worker is an unhealthy service
            healthy, problems = live.runner.health()
            if not healthy:
                return JSONResponse(status_code=503, content={"status": "failed", "version": __version__,
                                                              "problems": problems})
        return {"status": "ok", "version": __version__}

    @app.get("/api/startup", response_model=schemas.StartupInfo, tags=["service"],
             summary="Progress of the background start (features and the default model)")
    def startup_info() -> schemas.StartupInfo:
        return schemas.StartupInfo(**startup.snapshot())

    @app.get("/api/config", response_model=schemas.ConfigResponse, tags=["service"],
             summary="What the page needs to start: viser port, active model, sessions")
    def config(state: StateDep) -> schemas.ConfigResponse:
        from app.crop_sweep import MAX_SIZES
        from rainfall_core import settings as S
        from rainfall_core.model.tree import PRESETS, level_order_positions
        from rainfall_core.settings import describe

        return schemas.ConfigResponse(
            viser_port=app.state.viser_port, active_model_id=state.active_model_id, session_ids=state.session_ids,
            default_thresholds_mmh={str(d): [float(h) for h in t] for d, t in sorted(PRESETS["primary"].items())},
            threshold_level_order={str(d): list(level_order_positions(d))
                                   for d in range(int(S.DEPTH.minimum or 0), int(S.DEPTH.maximum or 0) + 1)},
            limits={**limits.published(), "max_body_bytes": max_body_bytes}, settings=describe(),
            startup=schemas.StartupInfo(**startup.snapshot()), cutoff=state.cutoff,
            crop_sweep={"max_sizes": MAX_SIZES})  # each size obeys settings.params.crop_size_m

    root = static_dir()
    plotly_js = plotly_js_path()

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(root / "index.html", media_type="text/html")

    @app.get("/vendor/plotly.min.js", include_in_schema=False)
    def plotly() -> FileResponse:
        return FileResponse(plotly_js, media_type="text/javascript", headers={"Cache-Control": "max-age=86400"})

    app.mount("/static", StaticFiles(directory=root), name="static")
    app.add_middleware(BodySizeLimit, max_bytes=max_body_bytes)
    return app
