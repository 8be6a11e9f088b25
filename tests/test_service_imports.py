"""No service imports another: what two services share lives in common/."""

from __future__ import annotations

import ast

from tests.support import REPO

# The services of a deployment and the autopilot's stand-in; the rigs (services/bench, services/pilot) drive
# the services' own code on purpose.
SERVICES = ("capture", "handpose", "gesture", "arbiter", "flightlink", "sim")
# Still to move down into common/ (tools and benches, not flight paths): (importer's service, imported service)
KNOWN = {("gesture", "handpose"), ("handpose", "capture")}


def _imports_between_services() -> set[tuple[str, str, str]]:
    found = set()
    for path in (REPO / "services").glob("*/*.py"):
        service = path.parent.name
        if service not in SERVICES:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = [node.module or ""] if isinstance(node, ast.ImportFrom) else \
                [a.name for a in node.names] if isinstance(node, ast.Import) else []
            for name in names:
                parts = name.split(".")
                if len(parts) > 1 and parts[0] == "services" and parts[1] != service:
                    found.add((service, parts[1], path.name))
    return found


def test_no_service_imports_another():
    crossing = {(a, b, f) for a, b, f in _imports_between_services() if (a, b) not in KNOWN}
    assert not crossing, f"services importing other services: {sorted(crossing)}"
