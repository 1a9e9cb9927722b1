"""Every JSON route declares a pydantic response model, so the OpenAPI spec describes what the UI reads."""

from __future__ import annotations

import dataclasses
import re
from typing import Any

from server.app import create_app
from server.settings import Settings

OTHER_ROUTES = ("/api/auth/",)  # access control's routes declare their own answers


def _refs(schema: Any) -> bool:
    """Whether a schema names a model somewhere (a ``$ref``), not only a bare object or array."""
    if isinstance(schema, dict):
        return "$ref" in schema or any(_refs(v) for v in schema.values())
    if isinstance(schema, list):
        return any(_refs(v) for v in schema)
    return False


FILE_ROUTES = re.compile(r"\.(jpg|png|svg|zip|html|mcap)$|/files/|/figure/|/log$|/report$")
"""Routes that answer a file, an image, HTML or plain text, not JSON."""


def test_every_json_route_declares_a_response_model(data_dir: Any) -> None:
    spec = create_app(Settings(data_dir=data_dir, auth=False)).openapi()
    checked, missing = 0, []
    for path, ops in spec["paths"].items():
        if not path.startswith("/api/") or path.startswith(OTHER_ROUTES) or FILE_ROUTES.search(path):
            continue
        for method, op in ops.items():
            ok = [r for code, r in op["responses"].items() if code.startswith("2")]
            schema = ok[0].get("content", {}).get("application/json", {}).get("schema") if ok else None
            checked += 1
            if not _refs(schema):
                missing.append(f"{method.upper()} {path}")
    assert not missing, f"JSON routes without a response model: {missing}"
    assert checked > 40
    # A model's fields are in the spec (what the UI reads of a robot, say).
    robot = spec["components"]["schemas"]["RobotView"]["properties"]
    assert {"robot_id", "alive", "control", "recording"} <= set(robot)


def test_row_models_list_every_field_of_their_rows() -> None:
    """The models of dataclass rows follow the rows: a field added there must be described here
    (a model drops fields it does not know). Edits answer with the row dataclass itself."""
    from server.catalog.sessions import SessionRow
    from server.link.model_push import Push
    from server.routes.deploy import PushView
    from server.routes.models import SessionView

    def names(cls: Any) -> set[str]:
        return {f.name for f in dataclasses.fields(cls)}

    assert set(SessionView.model_fields) == names(SessionRow) | {"lost"}
    assert set(PushView.model_fields) == names(Push) | {"fraction", "mb_per_s"}
