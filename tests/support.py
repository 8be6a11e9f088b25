"""Helpers for tests that run real services as real processes on a private embedded Zenoh mesh."""

from __future__ import annotations

import os
from pathlib import Path

from common.bus import BusConfig
from common.process import LocalMesh, ServiceProcess, ServiceStartError  # noqa: F401  (re-exported for the tests)
from common.process import service_env as _service_env

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("OMNIRACE_SHARED", REPO.parent / "shared")).resolve()


class Mesh(LocalMesh):
    """The tests' private mesh: vehicle `test`, INFO logs (tests read them), processes run from the repository."""

    def __init__(self, vehicle: str = "test"):
        super().__init__(vehicle, log_level=None, cwd=str(REPO))


def service_env(port_base: int, vehicle: str = "test", **extra: str) -> dict[str, str]:
    return _service_env(BusConfig.of_this_user(vehicle=vehicle, port_base=port_base), None, **extra)
