"""A pytest plugin that splits every test's time into XLA compile, tracing, lowering and the rest.

    PYTHONPATH=benchmarks python -m pytest -q -p pytest_compile_time [--compile-report FILE]

jax reports the duration of every trace, lowering and backend compile through `jax.monitoring`; the plugin sums
them per test and, at the end of the session, appends one line per test (slowest first) and a total line to
FILE (default compile_time.txt). Under pytest-xdist every worker appends its own block (its pid in the total
line). The default test run is compile-bound; this says by how much and where.
"""

from __future__ import annotations

import collections
import os
import time

import jax.monitoring
import pytest

EVENTS = {"backend": "/jax/core/compile/backend_compile_duration",
          "trace": "/jax/core/compile/jaxpr_trace_duration",
          "lower": "/jax/core/compile/jaxpr_to_mlir_module_duration"}

_current: collections.Counter = collections.Counter()
_rows: list[tuple[float, dict, str]] = []


def _listen(event: str, duration: float, **_) -> None:
    _current[event] += duration


jax.monitoring.register_event_duration_secs_listener(_listen)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--compile-report", default="compile_time.txt", help="file the per-test split is appended to")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    _current.clear()
    t0 = time.perf_counter()
    yield
    _rows.append((time.perf_counter() - t0, {k: _current[e] for k, e in EVENTS.items()}, item.nodeid))


def pytest_sessionfinish(session: pytest.Session) -> None:
    if not _rows:
        return
    path = session.config.getoption("--compile-report")
    with open(path, "a") as fh:
        for total, parts, node in sorted(_rows, key=lambda r: -r[0]):
            fh.write(f"{total:8.1f} s  " + "  ".join(f"{k} {v:7.1f}" for k, v in parts.items()) + f"  {node}\n")
        sums = {k: sum(r[1][k] for r in _rows) for k in EVENTS}
        fh.write(f"TOTAL pid {os.getpid()}: {sum(r[0] for r in _rows):.1f} s in {len(_rows)} tests, "
                 + ", ".join(f"{k} {v:.1f} s" for k, v in sums.items()) + "\n")
