"""The direction of imports between the layers (docs/architecture.md, "The tree").

Read from the source with :mod:`ast`, so a lazy import inside a function counts as much as one
at the top of a module.
"""

from __future__ import annotations

import ast
from collections.abc import Callable
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LOWER = ["catalog", "recording", "curate", "datasets", "learn", "jobs", "link", "closedloop", "synthetic"]
"""Packages of ``server/`` below the wiring: they never import the app, the services, routes or commands."""


def _imports(path: Path) -> set[str]:
    """Every absolute module name ``path`` imports (``from a.b import c`` counts ``a.b`` and ``a.b.c``)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out |= {f"{node.module}.{a.name}" for a in node.names}
    return out


def _modules(folder: str) -> list[Path]:
    files = sorted((ROOT / folder).rglob("*.py"))
    assert files, folder
    return files


def _offenders(files: list[Path], bad: Callable[[Path, str], bool]) -> list[str]:
    return [f"{p.relative_to(ROOT)} imports {m}" for p in files for m in sorted(_imports(p)) if bad(p, m)]


def test_the_agent_never_imports_the_server() -> None:
    assert _offenders(_modules("robot_agent"), lambda p, m: m == "server" or m.startswith("server.")) == []


def test_routes_do_not_import_each_other() -> None:
    from server.routes import ROUTER_MODULES

    routes = set(ROUTER_MODULES)
    assert routes <= {p.stem for p in _modules("server/routes")}

    def bad(p: Path, m: str) -> bool:
        parts = m.split(".")
        return parts[:2] == ["server", "routes"] and len(parts) > 2 and parts[2] in routes and parts[2] != p.stem

    assert _offenders(_modules("server/routes"), bad) == []


@pytest.mark.parametrize("package", LOWER)
def test_lower_layers_do_not_import_the_wiring(package: str) -> None:
    wiring = ("server.app", "server.services", "server.routes", "server.cli")
    assert _offenders(_modules(f"server/{package}"), lambda p, m: m.startswith(wiring)) == []


def test_the_robot_link_uses_only_the_agent_protocol() -> None:
    """``server/link`` speaks to agents; it knows nothing of recording, catalog or learning."""
    assert _offenders(_modules("server/link"), lambda p, m: m.startswith("server.") and not m.startswith("server.link")) == []


def test_product_code_does_not_import_synthetic_data() -> None:
    product = [p for p in _modules("server") if "synthetic" not in p.relative_to(ROOT).parts]
    assert _offenders(product, lambda p, m: m.startswith("server.synthetic")) == []


LAYERS = ["cli", "app", "errors", "connections", "routes", "services", "foxglove_live", "synthetic", "dagger", "integrity",
          "learn", "datasets", "curate", "closedloop", "jobs", "recording", "link", "catalog", "auth", "memory", "settings", "plots", "durable", "disk"]
"""``server``'s parts from the top down, as docs/architecture.md lists them."""
ALLOWED_UPWARD = {("server/catalog/edits.py", "curate")}
"""The one upward import: the catalog checks an edit with the pure edit rules inside its transaction."""


def _part(rel: Path) -> str:
    return rel.parts[1] if len(rel.parts) > 2 else rel.stem


def test_server_imports_point_down_the_layers() -> None:
    assert set(LAYERS) == {_part(p.relative_to(ROOT)) for p in _modules("server")} - {"__init__"}
    offenders = []
    for p in _modules("server"):
        rel = p.relative_to(ROOT)
        here = _part(rel)
        if here == "__init__":
            continue
        for m in _imports(p):
            parts = m.split(".")
            if parts[0] != "server" or len(parts) < 2 or parts[1] not in LAYERS or parts[1] == here:
                continue
            if LAYERS.index(parts[1]) < LAYERS.index(here) and (str(rel), parts[1]) not in ALLOWED_UPWARD:
                offenders.append(f"{rel} ({here}) imports {m}")
    assert offenders == []
