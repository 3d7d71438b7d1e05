"""Zenoh secured: TLS, user/password authentication and access control, with real sessions.

A router listens on ``tls/localhost:PORT`` with a users file (learner and one worker);
certificates come from a throw-away CA made with ``openssl`` for this test.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import pytest
import zenoh

from shared.net import free_port
from shared.transport import Keys, Security, TransportConfig, open_session, zenoh_config

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
KEYS = Keys("sec")


def openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True)


def make_pki(d: Path) -> dict[str, Path]:
    """A CA and one server certificate for localhost / 127.0.0.1, all PEM."""
    ca_key, ca, key, csr, cert = (d / n for n in ("ca.key", "ca.pem", "k.pem", "r.csr", "c.pem"))
    new_ec_key = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    openssl("req", "-x509", *new_ec_key, "-keyout", str(ca_key), "-out", str(ca), "-days", "2",
            "-subj", "/CN=deictic-test-ca")  # fmt: skip
    openssl("req", *new_ec_key, "-keyout", str(key), "-out", str(csr), "-subj", "/CN=localhost")
    ext = d / "ext.cnf"
    ext.write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    openssl("x509", "-req", "-in", str(csr), "-CA", str(ca), "-CAkey", str(ca_key),
            "-CAcreateserial", "-out", str(cert), "-days", "2", "-extfile", str(ext))  # fmt: skip
    return {"ca": ca, "cert": cert, "key": key}


def secret(path: Path, text: str) -> Path:
    path.write_text(text + "\n")
    path.chmod(0o600)
    return path


@pytest.fixture
def router(tmp_path: Path) -> Iterator[tuple[str, dict[str, Path], zenoh.Session]]:
    pki = make_pki(tmp_path)
    users = secret(tmp_path / "users.txt", "learner:l-secret\nw1:w-secret\ncell:c-secret")
    endpoint = f"tls/localhost:{free_port()}"
    sec = Security(users_file=users, tls_ca=pki["ca"], tls_cert=pki["cert"], tls_key=pki["key"])
    session = open_session(TransportConfig(mode="router", listen=(endpoint,), security=sec))
    try:
        yield endpoint, pki, session
    finally:
        session.close()


def client(endpoint: str, ca: Path, user: str, password: str, tmp: Path) -> zenoh.Session:
    """A client session that gives up after 3 s (the real ones retry for ever)."""
    sec = Security(user=user, password_file=secret(tmp / f"{user}.pw", password), tls_ca=ca)
    conf = zenoh_config(TransportConfig(connect=(endpoint,), security=sec))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(conf)


class Inbox:
    def __init__(self, session: zenoh.Session, key: str) -> None:
        self.got: list[bytes] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.got.append(sample.payload.to_bytes())

    def has(self, raw: bytes, timeout: float = 3.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self._lock:
                if raw in self.got:
                    return True
            time.sleep(0.05)
        return False


@pytest.mark.slow
def test_wrong_credentials_or_no_tls_cannot_connect(
    router: tuple[str, dict[str, Path], zenoh.Session], tmp_path: Path
) -> None:
    endpoint, pki, _ = router
    client(endpoint, pki["ca"], "w1", "w-secret", tmp_path).close()  # the right ones do
    for user, password in (("w1", "wrong"), ("nobody", "w-secret")):
        with pytest.raises(zenoh.ZError):
            client(endpoint, pki["ca"], user, password, tmp_path)
    plain = zenoh_config(TransportConfig(connect=(endpoint.replace("tls/", "tcp/"),)))
    plain.insert_json5("connect/timeout_ms", "2000")
    plain.insert_json5("connect/exit_on_failure", "true")
    with pytest.raises(zenoh.ZError):  # TLS port: a plain TCP session is not admitted
        zenoh.open(plain)


@pytest.mark.slow
def test_only_the_learner_publishes_weights_and_control(
    router: tuple[str, dict[str, Path], zenoh.Session], tmp_path: Path
) -> None:
    endpoint, pki, local = router
    learner = client(endpoint, pki["ca"], "learner", "l-secret", tmp_path)
    worker = client(endpoint, pki["ca"], "w1", "w-secret", tmp_path)
    try:
        at_worker = {k: Inbox(worker, k) for k in (KEYS.weights, KEYS.control)}
        at_learner = {
            k: Inbox(learner, k) for k in (KEYS.weights, KEYS.control, KEYS.all_transitions)
        }
        time.sleep(0.5)
        # The learner reaches the workers; so does a learner that is the router itself.
        learner.put(KEYS.weights, b"weights from the learner")
        local.put(KEYS.control, b"control from the router")
        assert at_worker[KEYS.weights].has(b"weights from the learner")
        assert at_worker[KEYS.control].has(b"control from the router")
        # A worker's transitions reach the learner; its weights and control do not.
        worker.put(KEYS.transitions("w1"), b"an episode")
        assert at_learner[KEYS.all_transitions].has(b"an episode")
        worker.put(KEYS.weights, b"forged weights")
        worker.put(KEYS.control, b"forged control")
        assert not at_learner[KEYS.weights].has(b"forged weights", 1.5)
        assert not at_learner[KEYS.control].has(b"forged control", 0.5)
        # Nor may it subscribe to the other workers' transitions.
        spy = Inbox(worker, KEYS.all_transitions)
        time.sleep(0.3)
        learner.put(KEYS.transitions("w2"), b"not for a worker")
        assert not spy.has(b"not for a worker", 1.0)
    finally:
        worker.close()
        learner.close()


@pytest.mark.slow
def test_a_cell_publishes_its_episodes_and_nothing_else(
    router: tuple[str, dict[str, Path], zenoh.Session], tmp_path: Path
) -> None:
    endpoint, pki, _ = router
    learner = client(endpoint, pki["ca"], "learner", "l-secret", tmp_path)
    cell = client(endpoint, pki["ca"], "cell", "c-secret", tmp_path)
    worker = client(endpoint, pki["ca"], "w1", "w-secret", tmp_path)
    try:
        keys = (KEYS.all_cells, KEYS.all_transitions, KEYS.weights, KEYS.control)
        at_learner = {k: Inbox(learner, k) for k in keys}
        at_cell = Inbox(cell, KEYS.control)
        at_worker = {k: Inbox(worker, k) for k in (KEYS.weights, KEYS.control)}
        time.sleep(0.5)
        # Its episodes reach the learner, and the learner's control (its acks) reaches it.
        cell.put(KEYS.cell("cell"), b"a cell episode")
        assert at_learner[KEYS.all_cells].has(b"a cell episode")
        learner.put(KEYS.control, b"acks")
        assert at_cell.has(b"acks")
        # Nothing else: no sim transitions, no weights, no control.
        cell.put(KEYS.transitions("cell"), b"forged transitions")
        cell.put(KEYS.weights, b"forged weights")
        cell.put(KEYS.control, b"forged control")
        assert not at_learner[KEYS.all_transitions].has(b"forged transitions", 1.0)
        assert not at_worker[KEYS.weights].has(b"forged weights", 0.5)
        assert not at_worker[KEYS.control].has(b"forged control", 0.5)
        # Nor may it read the weights, or a worker publish as a cell.
        spy = Inbox(cell, KEYS.weights)
        time.sleep(0.3)
        learner.put(KEYS.weights, b"not for a cell")
        assert not spy.has(b"not for a cell", 1.0)
        worker.put(KEYS.cell("cell"), b"a worker as a cell")
        assert not at_learner[KEYS.all_cells].has(b"a worker as a cell", 1.0)
    finally:
        worker.close()
        cell.close()
        learner.close()


def test_security_settings_are_checked_and_land_in_the_zenoh_config(tmp_path: Path) -> None:
    pki = make_pki(tmp_path)
    pw = secret(tmp_path / "pw", "s3")
    with pytest.raises(ValueError, match="together"):
        Security(user="w1")
    with pytest.raises(ValueError, match="together"):
        Security(tls_cert=pki["cert"])
    with pytest.raises(ValueError, match="mutual"):
        Security(tls_ca=pki["ca"], tls_mutual=True)
    with pytest.raises(ValueError, match="no such file"):
        Security(tls_ca=tmp_path / "missing.pem")
    sec = Security(user="w1", password_file=pw, tls_ca=pki["ca"], tls_cert=pki["cert"],
                   tls_key=pki["key"], tls_mutual=True)  # fmt: skip
    conf = zenoh_config(TransportConfig(connect=("tls/learner:7447",), security=sec))
    assert json.loads(conf.get_json("transport/auth/usrpwd"))["user"] == "w1"
    tls = json.loads(conf.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(pki["ca"]) and tls["enable_mtls"] is True
    assert tls["connect_certificate"] == str(pki["cert"])
    base = tmp_path / "base.json5"
    base.write_text("{ transport: { unicast: { max_sessions: 7 } } }")
    conf = zenoh_config(
        TransportConfig(connect=("tcp/h:1",), security=replace(Security(), zenoh_config=base))
    )
    assert conf.get_json("transport/unicast/max_sessions") == "7"


def test_the_compose_router_config_is_the_access_control_of_the_code() -> None:
    """compose/zenoh-router.json5 (for zenohd) cannot drift from access_control()."""
    from shared.transport import access_control

    root = Path(__file__).resolve().parents[1]
    conf = zenoh.Config.from_file(str(root / "compose" / "zenoh-router.json5"))
    acl = json.loads(conf.get_json("access_control"))
    want = access_control(["learner"], ["worker"], ["cell"])
    for subject in acl["subjects"]:  # zenoh fills the unused matchers in with nulls
        for k in [k for k, v in subject.items() if v is None]:
            del subject[k]
    assert {k: acl[k] for k in want} == want
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_secured_learner_and_workers_from_the_cli(tmp_path: Path) -> None:
    """``deictic learner --listen tls/... --users-file`` trains on a worker that logs in;
    a worker with a wrong password never gets in."""
    import sys

    deictic = str(Path(sys.executable).parent / "deictic")
    pki = make_pki(tmp_path)
    users = secret(tmp_path / "users.txt", "learner:l-secret\nw1:w-secret")
    endpoint = f"tls/localhost:{free_port()}"
    tls = ["--tls-ca", str(pki["ca"])]
    out = tmp_path / "run"
    learner = [deictic, "learner", "--listen", endpoint, "--users-file", str(users), *tls]
    learner += ["--tls-cert", str(pki["cert"]), "--tls-key", str(pki["key"]), "--run", "sec"]
    learner += ["--task", "grid-disk-3", "--episodes", "20", "--eval-every", "0"]
    learner += ["--eval-episodes", "2", "--no-progress", "--no-tensorboard", "--out", str(out)]

    def worker(wid: str, password: str) -> list[str]:
        pw = secret(tmp_path / f"{wid}.pw", password)
        return [deictic, "worker", "--connect", endpoint, "--run", "sec", "--id", wid,
                "--user", "w1", "--password-file", str(pw), *tls]  # fmt: skip

    procs = [
        subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for cmd in (learner, worker("good", "w-secret"), worker("bad", "nope"))
    ]
    try:
        assert procs[0].wait(timeout=100) == 0, procs[0].stdout.read().decode()[-2000:]  # type: ignore[union-attr]
        assert procs[1].wait(timeout=20) == 0  # told to stop by the learner
        time.sleep(0.5)
        assert procs[2].poll() is None  # still knocking: never admitted, never told stop
        done = json.loads(procs[1].stdout.read().decode().strip().splitlines()[-1])  # type: ignore[union-attr]
        assert done["episodes"] >= 1
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
