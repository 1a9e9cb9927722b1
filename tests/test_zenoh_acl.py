"""Zenoh security on loopback: the committed router/server/agent configs with TLS, user/password
and the access-control list. Only the server can command, only agents can publish frames.

Certificates are generated here at test time (throw-away test keys, never committed). To show
that a forbidden message did NOT arrive, a legitimate marker is sent after it along the same
path and waited for: once the marker is in, the forbidden message would have been too.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from robot_agent.zenoh_config import free_tcp_endpoint


CONF = Path(__file__).resolve().parent.parent / "docker" / "zenoh"
CMD, FRAMES = "steerlab/r1/cmd", "steerlab/r1/frames"


def make_test_pki(out: Path) -> dict[str, Path]:
    """A throw-away CA and a router certificate for localhost/127.0.0.1/zenohd (test only)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    def _name(cn: str) -> "x509.Name":
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    now = datetime.datetime.now(datetime.timezone.utc)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (
        x509.CertificateBuilder().subject_name(_name("steerlab test CA")).issuer_name(_name("steerlab test CA"))
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    san = x509.SubjectAlternativeName([x509.DNSName("localhost"), x509.DNSName("zenohd"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))])
    cert = (
        x509.CertificateBuilder().subject_name(_name("zenohd")).issuer_name(ca.subject).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(san, critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    paths = {"ca": out / "ca.pem", "cert": out / "router.pem", "key": out / "router-key.pem"}
    paths["ca"].write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    paths["cert"].write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    paths["key"].write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    return paths


def _fleet_acl():
    import importlib.util

    spec = importlib.util.spec_from_file_location("fleet_acl", CONF.parent / "fleet_acl.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _set(conf: "zenoh.Config", key: str, value: object) -> None:
    conf.insert_json5(key, json.dumps(value))


class Net:
    """The committed configs, re-pointed at a loopback port and the test certificates."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.pki = make_test_pki(tmp)
        self.endpoint = free_tcp_endpoint().replace("tcp/", "tls/")
        self.sessions: list = []

    def router_file(self) -> Path:
        """The committed router template with the ACL of robots r1 and r2, as the fleet script writes it."""
        path = self.tmp / "router.json5"
        path.write_text(_fleet_acl().render_router((CONF / "router.json5").read_text(), ["r1", "r2"]))
        return path

    def router(self) -> "zenoh.Session":
        conf = zenoh.Config.from_file(str(self.router_file()))
        _set(conf, "listen/endpoints", [self.endpoint])
        _set(conf, "transport/link/tls/root_ca_certificate", str(self.pki["ca"]))
        _set(conf, "transport/link/tls/listen_certificate", str(self.pki["cert"]))
        _set(conf, "transport/link/tls/listen_private_key", str(self.pki["key"]))
        _set(conf, "transport/auth/usrpwd/dictionary_file", str(CONF / "credentials.example.txt"))
        _set(conf, "transport/shared_memory/enabled", False)
        return self._open(conf)

    def client(self, role: str, user: str | None = "same", password: str | None = "same",
               robot: str = "r1") -> "zenoh.Session":
        """A session with the committed ``role`` config (an agent: robot ``robot``'s user)."""
        conf = zenoh.Config.from_file(str(CONF / f"{role}.json5"))
        if role == "agent":
            _set(conf, "transport/auth/usrpwd/user", f"robot-{robot}")
            _set(conf, "transport/auth/usrpwd/password", f"CHANGE-ME-{robot}")
        _set(conf, "connect/endpoints", [self.endpoint])
        _set(conf, "transport/link/tls/root_ca_certificate", str(self.pki["ca"]))
        _set(conf, "transport/shared_memory/enabled", False)
        if user != "same":
            _set(conf, "transport/auth/usrpwd/user", user)
        if password != "same":
            _set(conf, "transport/auth/usrpwd/password", password)
        return self._open(conf)

    def _open(self, conf: "zenoh.Config") -> "zenoh.Session":
        s = zenoh.open(conf)
        self.sessions.append(s)
        return s

    def close(self) -> None:
        for s in reversed(self.sessions):
            s.close()


class Inbox:
    """Collects payloads from a subscriber; ``wait`` blocks until one equals ``marker``."""

    def __init__(self, session: "zenoh.Session", key: str) -> None:
        self.items: list[bytes] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self.cond:
            self.items.append(sample.payload.to_bytes())
            self.cond.notify_all()

    def wait(self, marker: bytes, timeout: float = 3.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: marker in self.items, timeout)


def _deliver(session: "zenoh.Session", key: str, inbox: Inbox, payload: bytes) -> None:
    """Put until it arrives (subscriptions take a moment to propagate to a new publisher)."""
    for _ in range(100):
        session.put(key, payload)
        if inbox.wait(payload, 0.05):
            return
    raise AssertionError(f"{payload!r} never arrived on {key}")


@pytest.fixture
def net(tmp_path: Path):
    n = Net(tmp_path)
    n.router()
    yield n
    n.close()


def test_only_the_server_commands_and_only_agents_send_frames(net: Net) -> None:
    server, agent = net.client("server"), net.client("agent")
    agent_cmds, server_frames = Inbox(agent, CMD), Inbox(server, FRAMES)
    _deliver(server, CMD, agent_cmds, b"legit-cmd")
    _deliver(agent, FRAMES, server_frames, b"legit-frame")

    # A compromised robot (valid agent credentials) tries to drive robot r1.
    rogue_agent = net.client("agent")
    rogue_agent.put(CMD, b"rogue-cmd")
    _deliver(rogue_agent, FRAMES, server_frames, b"rogue-agent-marker")  # same link, after the rogue put
    _deliver(server, CMD, agent_cmds, b"cmd-marker-1")  # router queue to the agent, after the rogue put
    assert b"rogue-cmd" not in agent_cmds.items

    # Someone with the server's credentials tries to inject frames.
    rogue_server = net.client("server")
    rogue_server.put(FRAMES, b"forged-frame")
    _deliver(rogue_server, CMD, agent_cmds, b"rogue-server-marker")
    _deliver(agent, FRAMES, server_frames, b"frame-marker-1")
    assert b"forged-frame" not in server_frames.items


def test_a_robot_can_neither_speak_for_another_nor_hear_its_commands(net: Net) -> None:
    """Robot r2 (valid credentials of its own) tries to publish as r1 and to listen to r1's commands."""
    server, r1, r2 = net.client("server"), net.client("agent", robot="r1"), net.client("agent", robot="r2")
    server_frames, server_state = Inbox(server, FRAMES), Inbox(server, "steerlab/r1/state")
    r2_frames_seen = Inbox(server, "steerlab/r2/frames")
    r1_cmds, r2_spying = Inbox(r1, CMD), Inbox(r2, CMD)  # r2 subscribes to r1's commands
    r2_own_cmds = Inbox(r2, "steerlab/r2/cmd")
    _deliver(r1, FRAMES, server_frames, b"r1-frame")
    _deliver(server, CMD, r1_cmds, b"cmd-for-r1")
    _deliver(server, "steerlab/r2/cmd", r2_own_cmds, b"cmd-for-r2")  # r2 hears its own

    # r2 publishes frames and state as r1, then a marker on its own key along the same link.
    r2.put(FRAMES, b"forged-by-r2")
    r2.put("steerlab/r1/state", b"forged-state-by-r2")
    _deliver(r2, "steerlab/r2/frames", r2_frames_seen, b"r2-marker")
    _deliver(r1, FRAMES, server_frames, b"r1-marker")
    _deliver(r1, "steerlab/r1/state", server_state, b"r1-state-marker")
    assert b"forged-by-r2" not in server_frames.items
    assert b"forged-state-by-r2" not in server_state.items
    # Commands for r1 reach r1 (marker) and never r2, though r2 asked for them.
    _deliver(server, CMD, r1_cmds, b"cmd-marker")
    _deliver(server, "steerlab/r2/cmd", r2_own_cmds, b"cmd-for-r2-again")  # after r1's, to r2's link
    assert r2_spying.items == []
    # r2 cannot announce presence as r1 either.
    seen: list[str] = []
    sub = server.liveliness().declare_subscriber("steerlab/r1/alive", lambda s: seen.append(str(s.key_expr)), history=True)
    token = r2.liveliness().declare_token("steerlab/r1/alive")
    own = r2.liveliness().declare_token("steerlab/r2/alive")
    got_own = threading.Event()
    sub2 = server.liveliness().declare_subscriber("steerlab/r2/alive", lambda s: got_own.set(), history=True)
    assert got_own.wait(3.0)
    assert seen == []
    for t in (token, own, sub, sub2):
        t.undeclare()


@pytest.mark.parametrize("user,password", [(None, None), ("steerlab-server", "guess"), ("mallory", "CHANGE-ME-server")])
def test_clients_without_valid_credentials_are_refused(net: Net, user, password) -> None:
    server, agent = net.client("server"), net.client("agent")
    agent_cmds = Inbox(agent, CMD)
    _deliver(server, CMD, agent_cmds, b"legit-cmd")
    try:
        rogue = net.client("server", user=user, password=password)
    except zenoh.ZError:
        return  # refused at open: it cannot send anything
    # If the session opened at all, it has no router and its puts go nowhere.
    assert list(rogue.info.routers_zid()) == []
    rogue.put(CMD, b"rogue-cmd")
    _deliver(server, CMD, agent_cmds, b"cmd-marker")
    assert b"rogue-cmd" not in agent_cmds.items


def test_plain_tcp_is_not_accepted(net: Net) -> None:
    conf = zenoh.Config.from_file(str(CONF / "server.json5"))
    _set(conf, "connect/endpoints", [net.endpoint.replace("tls/", "tcp/")])
    with pytest.raises(zenoh.ZError):
        net._open(conf)


def _load_healthcheck():
    import importlib.util

    spec = importlib.util.spec_from_file_location("healthcheck_agent", CONF.parent / "healthcheck_agent.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_presence_reaches_server_and_agent_health_check(net: Net) -> None:
    server, agent = net.client("server"), net.client("agent")
    seen = threading.Event()
    sub = server.liveliness().declare_subscriber("steerlab/*/alive", lambda s: seen.set(), history=True)
    token = agent.liveliness().declare_token("steerlab/r1/alive")
    assert seen.wait(3.0), "the server never saw the agent's liveliness token"
    hc = _load_healthcheck()

    def agent_conf() -> "zenoh.Config":
        conf = zenoh.Config.from_file(str(CONF / "agent.json5"))
        _set(conf, "connect/endpoints", [net.endpoint])
        _set(conf, "transport/link/tls/root_ca_certificate", str(net.pki["ca"]))
        _set(conf, "transport/auth/usrpwd/user", "robot-r1")
        _set(conf, "transport/auth/usrpwd/password", "CHANGE-ME-r1")
        return conf

    assert hc.agent_alive("r1", agent_conf(), 2.0)
    assert not hc.agent_alive("r2", agent_conf(), 0.5)
    token.undeclare()
    sub.undeclare()


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="openssl CLI not installed")
def test_make_certs_script_output_works_with_the_committed_configs(tmp_path: Path) -> None:
    import subprocess

    out = tmp_path / "secrets"
    subprocess.run(["sh", str(CONF.parent / "make-certs.sh")], check=True, capture_output=True,
                   env={"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin:/usr/local/bin",
                        "STEERLAB_SECRETS_DIR": str(out), "STEERLAB_ROBOTS": "r1 r2"})
    assert "CHANGE-ME" not in (out / "server.json5").read_text()
    net = Net(tmp_path)
    net.pki = {"ca": out / "tls/ca.pem", "cert": out / "tls/router.pem", "key": out / "tls/router-key.pem"}
    try:
        router = zenoh.Config.from_file(str(out / "router.json5"))
        for key, value in (("listen/endpoints", [net.endpoint]), ("transport/link/tls/root_ca_certificate", str(net.pki["ca"])),
                           ("transport/link/tls/listen_certificate", str(net.pki["cert"])),
                           ("transport/link/tls/listen_private_key", str(net.pki["key"])),
                           ("transport/auth/usrpwd/dictionary_file", str(out / "credentials.txt"))):
            _set(router, key, value)
        net._open(router)
        clients = []
        for name in ("server", "agent-r1"):
            conf = zenoh.Config.from_file(str(out / f"{name}.json5"))
            _set(conf, "connect/endpoints", [net.endpoint])
            _set(conf, "transport/link/tls/root_ca_certificate", str(net.pki["ca"]))
            clients.append(net._open(conf))
        inbox = Inbox(clients[1], CMD)
        _deliver(clients[0], CMD, inbox, b"hello")
        with pytest.raises(zenoh.ZError):  # the example passwords no longer open the door
            net.client("server")
    finally:
        net.close()


# ------------------------------------------------------------------------------ deployment files
# No Docker engine runs here: docker-compose.yml is checked as data (structure, health checks,
# profiles, mounts) and its commands against the real CLI's options. Images are not built.

ROOT = CONF.parent.parent


def _compose() -> dict:
    import yaml

    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _flags(cmd) -> set[str]:
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}


def test_compose_services_healthchecks_and_profiles() -> None:
    doc = _compose()
    services = doc["services"]
    assert set(services) == {"zenohd", "server", "agent-sim", "agent-robot"}
    assert services["zenohd"]["image"].startswith("eclipse/zenoh:")
    for name, svc in services.items():
        hc = svc["healthcheck"]
        assert hc["test"][0] == "CMD" and len(hc["test"]) > 1, name
        assert {"interval", "timeout", "retries"} <= set(hc), name
    assert [n for n, s in services.items() if "profiles" in s] == ["agent-robot"]
    assert services["agent-robot"]["profiles"] == ["robot"]
    assert any(d.endswith(":/dev/arduino") for d in services["agent-robot"]["devices"])
    assert list(doc["volumes"]) == ["steerlab-data"]
    assert "steerlab-data:/data" in services["server"]["volumes"]
    for name in ("server", "agent-sim"):
        assert services[name]["depends_on"]["zenohd"]["condition"] == "service_healthy"
    # The UI is not published beyond loopback; the router speaks TLS only.
    assert services["server"]["ports"] == ["127.0.0.1:8000:8000"]
    router = zenoh.Config.from_file(str(CONF / "router.json5"))
    assert json.loads(router.get_json("transport/link/protocols")) == ["tls"]


def test_compose_mounts_and_dockerfiles_exist() -> None:
    services = _compose()["services"]
    generated = {"docker/secrets"}  # written by docker/make-certs.sh
    for name, svc in services.items():
        for vol in svc.get("volumes", []):
            src = vol.split(":")[0]
            if src.startswith("./"):
                rel = src[2:]
                assert (ROOT / rel).exists() or any(rel.startswith(g) for g in generated), (name, src)
        build = svc.get("build")
        if build:
            text = (ROOT / build["dockerfile"]).read_text()
            assert "python:3.11-slim" in text.replace("${PYTHON_VERSION}", "3.11")
    agent_df = (ROOT / "docker/agent.Dockerfile").read_text()
    # A FROM line can only use an ARG declared before the first FROM.
    assert agent_df.index("ARG TARGETARCH") < agent_df.index("FROM ")
    assert "FROM realsense-${TARGETARCH}" in agent_df


def test_compose_commands_use_real_cli_options() -> None:
    from robot_agent.cli import agent
    from robot_agent.hardware.base import CAMERAS, DRIVES

    from server.cli.serve import serve

    import robot_agent.backends.realsense  # noqa: F401  (registers "realsense")
    import robot_agent.backends.serial_drive  # noqa: F401  (registers "serial")

    services = _compose()["services"]
    for name, cmd in (("server", serve), ("agent-sim", agent), ("agent-robot", agent)):
        argv = services[name]["command"]
        assert argv[:2] == ["steerlab", cmd.name or argv[1]]
        unknown = {a for a in argv[2:] if a.startswith("--")} - _flags(cmd)
        assert not unknown, (name, unknown)
    robot = services["agent-robot"]["command"]
    assert robot[robot.index("--camera") + 1] in CAMERAS and robot[robot.index("--drive") + 1] in DRIVES
