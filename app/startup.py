"""The background start of ``rainfall serve``: the page and the 3D view answer at once while the
session's features and its model are prepared behind them.

:func:`start_in_background` loads the session (a manifest read: fast) and returns a fresh
:class:`app.state.InspectorState` plus a :class:`Startup` whose thread

- loads the given model file or the one stored with the session (``SESSION/model.rfm``), makes
  it active at once and then builds its dataset (the features) for its metrics; or
- builds the default dataset and trains the default model (depth 2, the paper's primary
  thresholds), makes it active and stores it with the session for the next start.

``Startup.snapshot()`` is what ``GET /api/startup`` returns and what the page and the viewer
show as progress; until the model is active the endpoints needing it answer 503 with the same
progress (see ``app.server``).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rainfall_core.errors import ConfigError, RainfallError


@dataclass
class Startup:
    """Progress of the background preparation. ``status``: running | done | failed.

    ``progress`` is 0..1; ``stage`` a short phrase (``building features``, ``training``, ...);
    ``error`` the one-line reason when failed; ``model_ready`` whether a model is active.
    """

    status: str = "running"
    stage: str = "starting"
    progress: float = 0.0
    error: str | None = None
    model_ready: bool = False
    #: Warnings of the session checks (e.g. an empty validation split), also shown on the page.
    warnings: list[str] = field(default_factory=list)
    started_s: float = field(default_factory=time.monotonic)
    finished_s: float | None = None
    #: The service is shutting down: a preparation cut short by it is not reported as failed.
    stopping: bool = False
    done: threading.Event = field(default_factory=threading.Event, repr=False)
    thread: threading.Thread | None = field(default=None, repr=False)

    def report(self, fraction: float, stage: str) -> None:
        self.progress = max(self.progress, min(1.0, float(fraction)))
        self.stage = stage

    @property
    def elapsed_s(self) -> float:
        end = self.finished_s if self.finished_s is not None else time.monotonic()
        return end - self.started_s

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready progress: status, stage, progress, error, model_ready, elapsed_s."""
        return {"status": self.status, "stage": self.stage, "progress": round(self.progress, 3),
                "error": self.error, "model_ready": self.model_ready, "elapsed_s": round(self.elapsed_s, 1)}

    def describe(self) -> str:
        """One line for a status bar: ``training (45 %, 12 s)``."""
        if self.status == "failed":
            return f"start-up failed: {self.error}"
        if self.status == "done":
            return "ready"
        return f"{self.stage} ({100 * self.progress:.0f} %, {self.elapsed_s:.0f} s)"

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)


def finished_startup() -> Startup:
    """A :class:`Startup` that is already done (a state prepared in the foreground)."""
    s = Startup(status="done", stage="done", progress=1.0, model_ready=True)
    s.finished_s = s.started_s
    s.done.set()
    return s


def start_in_background(session_dir: str | Path, *, model_path: str | Path | None = None,
                        log: bool = True) -> tuple[Any, Startup]:
    """The state of ``session_dir`` at once and its preparation on a background thread.

    The model to serve (``model_path``, else the session's stored one) is read here: a missing,
    damaged or unsupported model file is refused with a one-line error before any server starts
    (a few milliseconds; serving without it would leave the page without a model). Everything
    slower (features, training) runs on the thread. Returns ``(state, startup)``.
    """
    from app.state import SESSION_MODEL_NAME, InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import load_model, read_model_metadata

    session = load_session(session_dir)
    if model_path is not None and not Path(model_path).is_file():
        raise ConfigError(f"{model_path}: model file not found")
    stored = session.root / SESSION_MODEL_NAME
    path = Path(model_path) if model_path is not None else (stored if stored.is_file() else None)
    model = None
    if path is not None:
        try:
            model = (load_model(path), read_model_metadata(path).get("extra", {}))
        except RainfallError as exc:
            hint = "" if model_path is not None else f" (remove {path} to train the default model again)"
            raise ConfigError(f"{exc}{hint}") from None
    state = InspectorState([session], progress=False)
    state.isolate_builds()  # the features build in the low-priority worker, not in the service
    startup = Startup()
    startup.thread = threading.Thread(target=_prepare, args=(state, startup, path, model, log),
                                      name="rainfall-startup", daemon=True)
    startup.thread.start()
    return state, startup


def _prepare(state: Any, startup: Startup, path: Path | None, loaded: tuple[Any, dict] | None, log: bool) -> None:
    """The background start: ``path`` the model file read already (``loaded``: the model and its
    metadata's ``extra``), or None to train and store the default model."""
    from app.state import SESSION_MODEL_NAME
    from rainfall_core.evaluation import evaluate
    from rainfall_core.model import ModelConfig, save_model

    say = _log if log else (lambda message: None)
    sid = state.session_ids[0]
    stored = state.session(sid).root / SESSION_MODEL_NAME
    try:
        startup.report(0.01, "checking the session")
        from rainfall_core.session_checks import check_session

        for warning in check_session(state.dataset_config(state.default_settings(sid))).build_warnings:
            startup.warnings.append(warning)
            say(f"warning: {warning}")
        if path is not None and loaded is not None:
            startup.report(0.05, "loading the model")
            model, extra = loaded
            settings = state.settings_from_model_extra(sid, extra)
            entry = state.add_model(model, settings=settings, name=path.name, source="file", activate=True,
                                    record=state.record_from_model_extra(sid, extra, model))
            startup.model_ready = True
            say(f"model {path} (depth {model.depth}, thresholds {list(model.thresholds_)}); "
                f"building its features in the background")
            startup.report(0.1, "building features")
            from app.progress import following

            with following(lambda: state.build_progress(settings),
                           lambda p: startup.report(0.1 + 0.85 * p.fraction, f"building {p.text()}")):
                problem = state.problem(settings)
            entry.metrics = evaluate(model, problem)
        else:
            settings = state.default_settings(sid)
            config = ModelConfig()  # the paper's primary settings
            say(f"no model stored with the session: training the default model (depth {config.depth}, thresholds "
                f"{list(config.tree_thresholds)}) in the background")
            entry = state.train(config, settings, name="default", progress=startup.report, activate=True)
            startup.model_ready = True
            try:
                save_model(entry.model, stored,
                           extra={"dataset": state.dataset_extra(entry), "source": "rainfall serve"})
                say(f"stored the model as {stored}")
            except OSError as exc:
                say(f"could not store the model in the session folder ({exc.strerror}); it is used for this run only")
    except Exception as exc:  # noqa: BLE001 - reported on the page, the view and stderr; the servers keep running
        startup.error = str(exc) if isinstance(exc, RainfallError) else f"{type(exc).__name__}: {exc}"
        startup.status, startup.stage = "failed", "failed"
        if not startup.stopping:
            say(f"start-up failed: {startup.error}")
    else:
        startup.status, startup.stage, startup.progress = "done", "done", 1.0
        say(f"ready after {startup.elapsed_s:.1f} s")
    finally:
        startup.finished_s = time.monotonic()
        startup.done.set()


def _log(message: str) -> None:
    print(f"rainfall: {message}", file=sys.stderr, flush=True)
