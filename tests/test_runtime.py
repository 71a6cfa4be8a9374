"""The service runtime over a real router: liveliness, config and status
queryables, rejection counting, graceful stop."""
from __future__ import annotations

import zenoh

from conftest import zquery


def test_router_answers_config_and_status(router, zsession):
    cfg = zquery(zsession, "grind/cell0/router/config")
    assert cfg["cell"] == "cell0" and cfg["zenoh"]["listen"] == [router]
    status = zquery(zsession, "grind/cell0/router/status")
    assert status["service"] == "router" and status["mode"] == "router"
