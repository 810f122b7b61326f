"""The bridge's HTTP connection (gateway.client._KeepAlive) on a real socket: one connection reused,
a connection the server closed replaced without losing the request, and failures by kind."""

from __future__ import annotations

import socket
import threading
import time
from datetime import UTC, datetime

import pytest

from gateway.client import ServiceClient, ServiceError
from tests.bridge.fake_service import FakeService

AT = datetime(2017, 7, 1, 12, 0, tzinfo=UTC)


def _reading(ts: datetime) -> dict:
    return {"timestamp": ts.isoformat(), "zone_temp_c": 24.0, "outdoor_temp_c": 30.0, "solar_w_m2": 500.0,
            "occupancy": 1.0, "hvac_power_w": -1000.0, "supply_airflow_m3s": 0.1}


def test_requests_share_one_connection_and_the_query_is_encoded() -> None:
    with FakeService() as svc:
        client = ServiceClient(svc.url, "b1", "gw-token")
        for _ in range(5):
            client.post_readings([_reading(AT)])
            client.get_decision(AT)
        client.close()
        assert svc.connections == 1
        assert svc.decision_requests[-1] == AT.isoformat()  # the '+' of the offset arrived as '+'


def test_a_connection_the_server_closed_is_replaced_and_the_request_goes_through() -> None:
    with FakeService() as svc:
        client = ServiceClient(svc.url, "b1", "gw-token")
        client.get_decision(AT)
        # the server drops the idle keep-alive connection (its timeout, or a restart)
        conn = client._conn._conn  # type: ignore[union-attr]
        conn.sock.shutdown(socket.SHUT_RDWR)
        time.sleep(0.05)
        assert client.get_decision(AT)["supply_airflow_m3s"] >= 0.0
        assert svc.connections == 2
        client.close()


def test_the_http_error_names_the_route_and_status() -> None:
    with FakeService() as svc:
        client = ServiceClient(svc.url, "b1", "wrong-token")
        with pytest.raises(ServiceError) as err:
            client.get_decision(AT)
        assert err.value.kind == "http_401" and err.value.status == 401
        assert str(err.value).startswith("GET /decision: HTTP 401")


def test_a_refused_connection_is_connect_and_a_silent_server_is_timeout() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    with pytest.raises(ServiceError) as err:
        ServiceClient(f"http://127.0.0.1:{port}", "b1", "t", timeout_s=0.5).get_decision(AT)
    assert err.value.kind == "connect"

    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen()
    accepted: list[socket.socket] = []
    threading.Thread(target=lambda: accepted.append(silent.accept()[0]), daemon=True).start()
    try:
        client = ServiceClient(f"http://127.0.0.1:{silent.getsockname()[1]}", "b1", "t", timeout_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(ServiceError) as err:
            client.post_readings([_reading(AT)])
        assert err.value.kind == "timeout" and time.monotonic() - t0 < 3.0
    finally:
        for s in accepted:
            s.close()
        silent.close()


def test_a_service_url_that_is_not_http_fails_each_request_as_a_connection_failure() -> None:
    client = ServiceClient("localhost:8000", "b1", "t")  # no scheme
    with pytest.raises(ServiceError, match="must be http") as err:
        client.get_decision(AT)
    assert err.value.kind == "connect"
