"""The policy server's client against a server that closes a kept-alive connection as
the next request goes out (uvicorn's idle timeout racing a cell's slow step): it sends
that request once more on a fresh connection, counts it, and gives up after one."""

from __future__ import annotations

import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from shared.api import OutcomeReport
from shared.api_client import ApiClient, ApiClientConfig, PolicyServerError

BODY = b'{"result": "unknown_version", "record": null}'
ANSWER = (
    b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: "
    + str(len(BODY)).encode()
    + b"\r\n\r\n"
    + BODY
)
REPORT = OutcomeReport(
    episode="r-0", policy_version="0123456789abcdef", success=True, label_source="judge"
)


def _read_request(conn: socket.socket) -> bool:
    """Read one request (headers and body); False when the peer closed first."""
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        if not chunk:
            return False
        data += chunk
    head, rest = data.split(b"\r\n\r\n", 1)
    length = next(
        (
            int(h.split(b":")[1])
            for h in head.split(b"\r\n")
            if h.lower().startswith(b"content-length")
        ),
        0,
    )
    while len(rest) < length:
        rest += conn.recv(65536)
    return True


@contextmanager
def dropping_server(answers_per_connection: int) -> Iterator[tuple[str, list[int]]]:
    """Answers ``answers_per_connection`` requests on each connection, then reads the
    next one and closes without a word; yields its URL and the requests each
    connection read."""
    srv = socket.create_server(("127.0.0.1", 0))
    seen: list[int] = []
    stop = threading.Event()

    def serve() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            with conn:
                n = 0
                while _read_request(conn):
                    n += 1
                    if n > answers_per_connection:
                        break  # closes with the request unanswered
                    conn.sendall(ANSWER)
                seen.append(n)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{srv.getsockname()[1]}", seen
    finally:
        stop.set()
        t.join(5)
        srv.close()


def test_a_request_on_a_connection_the_server_dropped_is_sent_once_more() -> None:
    with dropping_server(1) as (url, seen), ApiClient(ApiClientConfig(url)) as client:
        assert client.report_outcome(REPORT).result == "unknown_version"
        assert client.retries == 0
        # The kept-alive connection takes the second request and is closed under it.
        assert client.report_outcome(REPORT).result == "unknown_version"
        assert client.retries == 1


def test_a_server_that_never_answers_fails_after_the_one_retry() -> None:
    with dropping_server(0) as (url, seen), ApiClient(ApiClientConfig(url)) as client:
        with pytest.raises(PolicyServerError, match="unreachable"):
            client.report_outcome(REPORT)
        assert client.retries == 1
