"""Bad API requests are 4xx naming what is wrong (issue 22): a deeply nested exclude_boxes query
(it was a 500 from a RecursionError), booleans in number fields (``true`` was taken as 1.0),
model files whose symbolic links lead out of the session (403, also through a link loop)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from synthetic_session import Spec, write_session

from app.server import create_app
from app.state import InspectorState
from rainfall_core.io.session import load_session


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("api") / "s", Spec(rates_mmh=(10.0, 40.0), segment_s=30.0)).root


@pytest.fixture(scope="module")
def client(session_dir) -> Iterator[tuple[TestClient, str]]:
    state = InspectorState([load_session(session_dir)])
    with TestClient(create_app(state)) as c:
        yield c, state.session_ids[0]
    state.close()


def test_a_deeply_nested_exclude_boxes_query_is_a_422(client) -> None:
    c, sid = client
    nested = "[" * 1500 + "]" * 1500  # within the query's 4000 characters, deeper than Python's recursion
    r = c.get(f"/api/sessions/{sid}/recordings/run/frames", params={"exclude_boxes": nested})
    assert r.status_code == 422, r.text
    assert "exclude_boxes" in r.json()["detail"] and "nested too deeply" in r.json()["detail"]


@pytest.mark.parametrize("field,value", [("intensity_min", True), ("intensity_max", False), ("crop_size_m", True),
                                         ("depth", True), ("exclude_boxes", [[True, 0, 0, 1, 1, 1]])])
def test_booleans_are_no_numbers_in_requests(client, field, value) -> None:
    c, sid = client
    r = c.post("/api/models", json={"session_id": sid, field: value})
    assert r.status_code == 422, r.text
    assert field in r.json()["detail"] and "valid" in r.json()["detail"]


def test_model_files_whose_links_lead_out_of_the_session_are_403(client, session_dir, tmp_path) -> None:
    c, sid = client
    outside = tmp_path / "outside.rfm"
    outside.write_bytes(b"not read")
    loop = tmp_path / "loop.rfm"
    loop.symlink_to(loop)  # outside the session, and leading nowhere
    models = session_dir / "models"
    models.mkdir()
    try:
        (models / "out.rfm").symlink_to(outside)
        (models / "loop.rfm").symlink_to(loop)
        for name in ("out.rfm", "loop.rfm"):
            r = c.post("/api/models/import", json={"session_id": sid, "path": f"models/{name}"})
            assert r.status_code == 403, r.text
            assert "outside the session folder" in r.json()["detail"]
        listed = c.get(f"/api/sessions/{sid}").json()["model_files"]
        assert not [f for f in listed if f.startswith("models/")]  # not offered for import either
    finally:
        for p in models.iterdir():
            p.unlink()
        models.rmdir()
