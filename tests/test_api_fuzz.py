"""Schemathesis against the app's own OpenAPI spec: no input may cause a server error (5xx).

Every operation of every router gets schema-valid (positive) and schema-violating (negative)
requests, bounded per operation so the run stays well under a minute, against the real app
under uvicorn with login on (as an operator, so requests reach the routes). Deterministic
(derandomized), so a failure reproduces. 501 (a feature missing an optional package) and 503
(a part that is not running) are answers, not crashes; any other 5xx fails.
"""

from __future__ import annotations

import time
from typing import Any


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
    assert elapsed < 90, f"fuzzing took {elapsed:.0f} s"
