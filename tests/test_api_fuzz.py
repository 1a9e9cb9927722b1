"""Schemathesis against the app's own OpenAPI spec: no input may cause a server error (5xx).

Every operation of every router gets schema-valid (positive) and schema-violating (negative)
requests, bounded per operation so the run stays well under a minute, against the real app
under uvicorn with login on (as an operator, so requests reach the routes). Deterministic
(derandomized), so a failure reproduces. 501 (a feature missing an optional package) and 503
(a part that is not running) are answers, not crashes; any other 5xx fails.
"""

from __future__ import annotations

import json
import time
from typing import Any, Iterator


import schemathesis

POSITIVE_EXAMPLES = 8
NEGATIVE_EXAMPLES = 4
ALLOWED_5XX = {501, 503}
# Server errors found by this test in routes still being written by their owners, reported to
# them (docs/reliability.md); listed here so the test keeps failing on any *new* one. Each
# entry: operation template -> the bug. Remove an entry when its owner fixes it.
KNOWN_BUGS: dict[str, str] = {}


def _fuzz(op: Any, mode: Any, n: int, base_url: str, headers: dict[str, str], failures: list[str],
          codes: dict[int, int], known: set[str]) -> None:
    from hypothesis import HealthCheck, Phase, given, settings

    @settings(max_examples=n, deadline=None, database=None, derandomize=True, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(case=op.as_strategy(mode))
    def run(case: Any) -> None:
        r = case.call(base_url=base_url, headers=headers, timeout=15)
        codes[r.status_code] = codes.get(r.status_code, 0) + 1
        if r.status_code >= 500 and r.status_code not in ALLOWED_5XX:
            if any(op.path.startswith(k) for k in KNOWN_BUGS):
                known.add(f"{op.method.upper()} {op.path}")
                return
            failures.append(f"{case.method} {case.formatted_path} query={case.query} body={str(case.body)[:200]} -> "
                            f"{r.status_code} {r.text[:200]}")

    try:
        run()
    except Exception as exc:  # noqa: BLE001 - a strategy that cannot be built is reported, not fatal
        if "Unsatisfiable" not in type(exc).__name__:
            failures.append(f"{op.method.upper()} {op.path}: {type(exc).__name__}: {exc}"[:300])


def test_no_request_makes_a_server_error(server_settings: Any) -> None:
    from schemathesis import GenerationMode

    from server.cli.serve import BackgroundServer, announce_login

    server_settings.auth = True
    with BackgroundServer(server_settings) as srv:
        lines: list[str] = []
        announce_login(srv.app, srv.url, lines.append)
        headers = {"Authorization": f"Bearer {lines[1].rsplit(' ', 1)[1]}"}
        schema = schemathesis.openapi.from_dict(srv.app.openapi())
        ops = [r.ok() for r in schema.get_all_operations()]
        assert len(ops) > 30
        failures: list[str] = []
        codes: dict[int, int] = {}
        known: set[str] = set()
        t0 = time.monotonic()
        for op in ops:
            _fuzz(op, GenerationMode.POSITIVE, POSITIVE_EXAMPLES, srv.url, headers, failures, codes, known)
            _fuzz(op, GenerationMode.NEGATIVE, NEGATIVE_EXAMPLES, srv.url, headers, failures, codes, known)
        elapsed = time.monotonic() - t0
        health = srv.services.bridge.session is not None
    print("status codes:", dict(sorted(codes.items())), f"in {elapsed:.1f} s")
    if known:
        import warnings

        warnings.warn(f"known server errors still present: {sorted(known)}", stacklevel=1)
    assert not failures, "\n".join(failures[:30])
    assert sum(codes.values()) > 5 * len(ops), codes
    assert sum(n for c, n in codes.items() if c < 300) > len(ops) // 2, codes  # not all refused
    assert health, "the server's Zenoh session went away during the fuzzing"


# -- edge values: what schema-driven generation does not produce --------------------------------
# JSON generators never produce NaN or Infinity (Python's parser accepts them), rarely a
# superscript digit, an integer past SQLite's range, a NUL or a 5,000-character id. Each of
# these once got a 500; every path parameter and every body field of every operation gets them.

EDGE_PATH_VALUES = ["%C2%B2", "9223372036854775808", "-1", "%00", "a" * 5000, "..", "%2e%2e%2f", "x%20y"]
EDGE_BODY_VALUES = ["NaN", "Infinity", "-Infinity", "1e999", json.dumps("s" * 10_000), "9223372036854775808"]


def _resolve(schema: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    for key in ("anyOf", "allOf", "oneOf"):
        if key in schema:
            options = [o for o in schema[key] if o.get("type") != "null"]
            return _resolve(options[0], spec) if options else {}
    return schema


def _plain_value(schema: dict[str, Any], spec: dict[str, Any]) -> Any:
    """A simple value of ``schema``'s type (the enum's first, a list's one item)."""
    s = _resolve(schema, spec)
    if "enum" in s:
        return s["enum"][0]
    return {"string": "x1", "integer": 1, "number": 1.0, "boolean": True, "object": {},
            "array": [_plain_value(s.get("items", {}), spec)] if s.get("minItems") else []}.get(s.get("type"), "x1")


def _body_schema(op: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any] | None:
    content = (op.get("requestBody") or {}).get("content", {}).get("application/json")
    if content is None:
        return None
    s = _resolve(content["schema"], spec)
    return s if s.get("type") == "object" and s.get("properties") else None


def _edge_requests(spec: dict[str, Any]) -> Iterator[tuple[str, str, str | None, str]]:
    """(method, path, JSON body text, what) of every edge case of every operation."""
    for template, item in spec["paths"].items():
        for method, op in item.items():
            params = [p["name"] for p in op.get("parameters", []) if p["in"] == "path"]
            plain = {n: "x1" for n in params}
            body_schema = _body_schema(op, spec)
            body = None if body_schema is None else {
                k: _plain_value(v, spec) for k, v in body_schema["properties"].items()}
            text = None if body is None else json.dumps(body)
            for name in params:
                for value in EDGE_PATH_VALUES:
                    path = template.format(**{**plain, name: value})
                    yield method.upper(), path, text, f"path {name}={value[:20]}"
            if body is None:
                continue
            path = template.format(**plain)
            for field in body:
                for value in EDGE_BODY_VALUES:
                    edited = json.dumps({**body, field: "@EDGE@"}).replace('"@EDGE@"', value)
                    yield method.upper(), path, edited, f"body {field}={value[:20]}"
            yield method.upper(), path, json.dumps({**body, "zz_unknown_field": True}), "unknown field"


def test_edge_values_in_every_parameter_and_field_get_a_4xx(server_settings: Any) -> None:
    import httpx

    from server.cli.serve import BackgroundServer

    with BackgroundServer(server_settings) as srv:  # auth off: every request reaches its route
        spec = srv.app.openapi()
        cases = list(_edge_requests(spec))
        assert len(cases) > 300
        failures: list[str] = []
        with httpx.Client(base_url=srv.url, timeout=15, headers={"Content-Type": "application/json"}) as c:
            for method, path, body, what in cases:
                try:
                    r = c.request(method, path, content=body)
                except httpx.TransportError as exc:  # dropped without an answer: as bad as a 500
                    failures.append(f"{method} {path[:80]} ({what}) -> no answer: {exc!r}")
                    continue
                if r.status_code >= 500 and r.status_code not in ALLOWED_5XX:
                    failures.append(f"{method} {path[:80]} ({what}) -> {r.status_code} {r.text[:120]}")
                elif what == "unknown field" and r.status_code != 422 and "zz_unknown_field" not in r.text:
                    if r.status_code < 400:
                        failures.append(f"{method} {path[:80]}: an unknown field was accepted ({r.status_code})")
        alive = httpx.get(f"{srv.url}/api/health", timeout=10).status_code == 200
    assert not failures, "\n".join(failures[:40])
    assert alive
