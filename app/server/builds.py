"""Heavy GET requests (window features of a new crop box, noise frames, a dataset's targets,
the evaluation points of a model whose dataset is not in memory) as
background builds: the work runs on the state's build threads (and, under ``rainfall serve``, in a
low-priority worker process), never on the request path.

:func:`answer_when_built` starts the build (or joins the one running for the same key: identical
concurrent requests are computed once), awaits it without holding a worker thread for up to
``app.state.build_wait_s`` seconds and returns the JSON response; a build that takes longer is
answered ``202`` with ``{"building": true, "stage", "detail", "elapsed_s", "retry_after_s", "progress"}``
(the build's frames read of all, time left, or that it is queued for the worker) and a
``Retry-After`` header, and the same request asked again picks up the result.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import Future

from fastapi import Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from app.state import DatasetSettings, InspectorState

#: Seconds a client is told to wait before asking again for a build that is still running.
RETRY_AFTER_S = 2


async def answer_when_built(request: Request, state: InspectorState, key: tuple, what: str,
                            build: Callable[[], BaseModel], *, ready: bool = False,
                            settings: DatasetSettings | None = None, recording: str | None = None) -> Response:
    """The response of ``build()`` (serialized on the build thread), or 202 while it runs.

    ``ready``: what ``build`` needs is cached (it is cheap): run it on the API's worker threads
    and never queue it behind long builds. ``settings`` / ``recording``: the dataset the build
    makes features for; the 202 answer carries that build's progress (frames read, time left,
    or queued) as ``progress`` and in its ``detail``."""
    if ready:
        body = await run_in_threadpool(lambda: build().model_dump_json().encode())
        return Response(content=body, media_type="application/json")
    wait_s = float(getattr(request.app.state, "build_wait_s", 5.0))
    fut: Future = state.start_build(key, lambda: build().model_dump_json().encode())
    waited = asyncio.wrap_future(fut)
    # Once this request has been answered 202, no one awaits ``waited``: a build that then fails
    # (a frame index out of range is a 404 for the request that asks again) would be logged as
    # "Future exception was never retrieved" with its traceback, once per 202 answered.
    waited.add_done_callback(_retrieve)
    try:
        body = await asyncio.wait_for(asyncio.shield(waited), timeout=wait_s)
    except TimeoutError:
        elapsed = state.build_elapsed_s(key)
        work = state.build_progress(settings, recording) if settings is not None else None
        detail = f"{what} are being built ({elapsed:.0f} s so far)"
        if work is not None:
            detail += f": {work.text()}"
        return JSONResponse(status_code=202, headers={"Retry-After": str(RETRY_AFTER_S)},
                            content={"building": True, "stage": f"building {what}", "detail": f"{detail}; ask again",
                                     "elapsed_s": round(elapsed, 1), "retry_after_s": RETRY_AFTER_S,
                                     "progress": None if work is None else work.snapshot()})
    return Response(content=body, media_type="application/json")


def _retrieve(fut: asyncio.Future) -> None:
    """Mark the outcome of ``fut`` as seen (the request asking again gets it from the state)."""
    if not fut.cancelled():
        fut.exception()
