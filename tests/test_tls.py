"""zenoh TLS, mTLS and access control through ``--config``, on loopback, with certificates made here.

Every side gets a zenoh JSON5 file, opened through ``cosim.core.bus.BusConfig(config_file=...)`` exactly as
``cosim run --config`` and ``cosim controller --config`` open theirs. Keys are zenoh 1.10's
(``transport/link/tls/{root_ca_certificate, listen_certificate, listen_private_key, enable_mtls,
connect_certificate, connect_private_key}``; unknown keys are rejected by zenoh, so a typo fails here).
"""

import datetime
import ipaddress
import json
import time
from pathlib import Path

import pytest
import zenoh
from conftest import spawn_controller, wait_alive
from test_bus import make_cmd, make_obs

from cosim.core import bus

x509 = pytest.importorskip("cryptography.x509")
from cryptography.hazmat.primitives import hashes, serialization  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # noqa: E402

CMD_KEYS = "cosim/*/av/*/cmd"


# --- certificates ---------------------------------------------------------------------------------


def _name(cn: str):
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _write(d: Path, stem: str, key, cert) -> None:
    (d / f"{stem}.key").write_bytes(
        key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    )
    (d / f"{stem}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(d: Path, stem: str):
    """A self-signed CA (EC P-256), written as ``<stem>.pem`` / ``<stem>.key``; returns (key, cert)."""
    now = datetime.datetime.now(datetime.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(stem))
        .issuer_name(_name(stem))
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .sign(key, hashes.SHA256())
    )
    _write(d, stem, key, cert)
    return key, cert


def make_leaf(d: Path, cn: str, ca, stem: str | None = None) -> None:
    """A certificate for ``cn`` (server and client use, SAN 127.0.0.1 and localhost) signed by ``ca``.

    Written as ``<stem>.pem`` / ``<stem>.key`` (``stem`` defaults to ``cn``).
    """
    ca_key, ca_cert = ca
    now = datetime.datetime.now(datetime.timezone.utc)
    key = ec.generate_private_key(ec.SECP256R1())
    san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(cn))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=1))
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    _write(d, stem or cn, key, cert)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    """ca + sim/controller/intruder certificates; rogue-ca + stranger (a certificate of another CA)."""
    d = tmp_path_factory.mktemp("certs")
    ca = make_ca(d, "ca")
    for cn in ("sim", "controller", "intruder"):
        make_leaf(d, cn, ca)
    make_leaf(d, "stranger", make_ca(d, "rogue-ca"))
    return d


# --- zenoh config files ---------------------------------------------------------------------------


def tls_config(
    path: Path,
    certs: Path,
    *,
    listen: str | None = None,
    connect: str | None = None,
    cert: str | None = None,
    mtls: bool = False,
    ca: str = "ca",
    acl: dict | None = None,
) -> Path:
    """Write a zenoh JSON5 config: peer mode, no scouting, TLS with the given certificate."""
    tls: dict = {"root_ca_certificate": str(certs / f"{ca}.pem")}
    if listen:
        tls |= {"listen_certificate": str(certs / f"{cert}.pem"), "listen_private_key": str(certs / f"{cert}.key")}
    if mtls:
        tls["enable_mtls"] = True
    if cert:
        tls |= {"connect_certificate": str(certs / f"{cert}.pem"), "connect_private_key": str(certs / f"{cert}.key")}
    conf = {
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": [listen] if listen else []},
        "connect": {"endpoints": [connect] if connect else []},
        "transport": {"link": {"tls": tls}},
    }
    if acl is not None:
        conf["access_control"] = acl
    path.write_text("// written by tests/test_tls.py\n" + json.dumps(conf, indent=2))
    return path


def deny_put_on_commands(common_names: list[str]) -> dict:
    """The simulator's ACL: everything allowed, except ``put`` on command keys by these certificates."""
    return {
        "enabled": True,
        "default_permission": "allow",
        "rules": [
            {
                "id": "no-commands",
                "permission": "deny",
                "flows": ["ingress"],
                "messages": ["put"],
                "key_exprs": [CMD_KEYS],
            }
        ],
        "subjects": [{"id": "untrusted", "cert_common_names": common_names}],
        "policies": [{"rules": ["no-commands"], "subjects": ["untrusted"]}],
    }


@pytest.fixture
def tls_endpoint():
    return f"tls/127.0.0.1:{bus.free_tcp_port()}"


def open_conf(path: Path):
    return bus.open_session(bus.BusConfig(config_file=path))


def receive(sub, timeout: float) -> list:
    """Samples that arrive on ``sub`` within ``timeout`` seconds (returns at the first one)."""
    t0, got = time.monotonic(), []
    while time.monotonic() - t0 < timeout:
        s = sub.try_recv()
        if s is not None:
            got.append(s)
            break
        time.sleep(0.002)
    return got


def put_until_received(pub_session, sub, key: str, payload: bytes, timeout: float = 5.0):
    """Put repeatedly until one arrives (the TLS handshake takes a moment); the sample, or None."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        pub_session.put(key, payload)
        got = receive(sub, 0.05)
        if got:
            return got[0]
    return None


# --- tests ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("mtls", [False, True], ids=["tls", "mtls"])
def test_put_over_tls_arrives(tmp_path, certs, tls_endpoint, mtls):
    server = tls_config(tmp_path / "sim.json5", certs, listen=tls_endpoint, cert="sim", mtls=mtls)
    client = tls_config(
        tmp_path / "ctl.json5", certs, connect=tls_endpoint, cert="controller" if mtls else None, mtls=mtls
    )
    with open_conf(server) as sim:
        sub = sim.declare_subscriber(CMD_KEYS, zenoh.handlers.FifoChannel(64))
        with open_conf(client) as ctl:
            cmd = make_cmd(run="tls")
            s = put_until_received(ctl, sub, bus.key_cmd("tls", "av0"), bus.encode(cmd))
            assert s is not None, "no sample over TLS"
            assert bus.decode(s.payload.to_bytes(), bus.Command) == cmd
            assert str(s.key_expr) == "cosim/tls/av/av0/cmd"


@pytest.mark.slow
@pytest.mark.parametrize("who", ["no-certificate", "other-ca", "plain-tcp"])
def test_mtls_rejects_clients_without_a_valid_certificate(tmp_path, certs, tls_endpoint, who):
    """mTLS: a client with no certificate, or one of another CA, or plain TCP, delivers nothing in 3 s."""
    server = tls_config(tmp_path / "sim.json5", certs, listen=tls_endpoint, cert="sim", mtls=True)
    if who == "plain-tcp":
        client = tmp_path / "plain.json5"
        client.write_text(
            json.dumps(
                {
                    "mode": "peer",
                    "scouting": {"multicast": {"enabled": False}},
                    "connect": {"endpoints": [tls_endpoint.replace("tls/", "tcp/")]},
                }
            )
        )
    elif who == "other-ca":  # trusts the real CA (so it accepts the server) but presents a rogue certificate
        client = tls_config(tmp_path / "ctl.json5", certs, connect=tls_endpoint, cert="stranger", mtls=True)
    else:
        client = tls_config(tmp_path / "ctl.json5", certs, connect=tls_endpoint, mtls=True)
    with open_conf(server) as sim:
        sub = sim.declare_subscriber(CMD_KEYS, zenoh.handlers.FifoChannel(64))
        with open_conf(client) as intruder:  # peer mode: the session opens even if the link fails
            assert put_until_received(intruder, sub, bus.key_cmd("r", "av0"), bus.encode(make_cmd()), 3.0) is None
            assert not list(sim.info.peers_zid())  # no zenoh session was established at all


@pytest.mark.slow
def test_controller_process_over_mtls(tmp_path, certs, tls_endpoint):
    """A real ``cosim controller --config ctl.json5`` answers observations over mTLS."""
    server = tls_config(tmp_path / "sim.json5", certs, listen=tls_endpoint, cert="sim", mtls=True)
    client = tls_config(tmp_path / "ctl.json5", certs, connect=tls_endpoint, cert="controller", mtls=True)
    run = "t-tls"
    with open_conf(server) as sim:
        token = sim.liveliness().declare_token(bus.key_sim(run))
        sub = sim.declare_subscriber(f"cosim/{run}/av/*/cmd", zenoh.handlers.FifoChannel(64))
        pub = sim.declare_publisher(bus.key_obs(run, "av0"))
        proc = spawn_controller(run, ["av0"], tls_endpoint, extra=("--config", str(client)))
        try:
            wait_alive(sim, run, ["av0"], timeout=30)
            pub.put(bus.encode(make_obs(run=run, step=0)))
            got = receive(sub, 10.0)
            assert got, "no command over mTLS"
            cmd = bus.decode(got[0].payload.to_bytes(), bus.Command)
            assert (cmd.run, cmd.av, cmd.step) == (run, "av0", 0)
        finally:
            token.undeclare()
            rc = proc.wait(timeout=20)
    assert rc == 0, proc.stderr.read()


@pytest.mark.slow
def test_access_control_denies_commands_of_an_untrusted_certificate(tmp_path, certs, tls_endpoint):
    """The simulator's ACL denies ``put`` on command keys to certificate CN ``intruder``.

    The trusted controller process (CN ``controller``) gets its command through; the intruder (same CA,
    so TLS itself admits it) is connected and may publish elsewhere, but its commands never arrive.
    """
    acl = deny_put_on_commands(["intruder"])
    server = tls_config(tmp_path / "sim.json5", certs, listen=tls_endpoint, cert="sim", mtls=True, acl=acl)
    good = tls_config(tmp_path / "ctl.json5", certs, connect=tls_endpoint, cert="controller", mtls=True)
    bad = tls_config(tmp_path / "bad.json5", certs, connect=tls_endpoint, cert="intruder", mtls=True)
    run = "t-acl"
    with open_conf(server) as sim:
        token = sim.liveliness().declare_token(bus.key_sim(run))
        cmds = sim.declare_subscriber(f"cosim/{run}/av/*/cmd", zenoh.handlers.FifoChannel(64))
        other = sim.declare_subscriber(f"cosim/{run}/probe", zenoh.handlers.FifoChannel(64))
        pub = sim.declare_publisher(bus.key_obs(run, "av0"))
        proc = spawn_controller(run, ["av0"], tls_endpoint, extra=("--config", str(good)))
        try:
            with open_conf(bad) as intruder:
                # The intruder is connected: a put on a key the ACL does not cover arrives.
                assert put_until_received(intruder, other, f"cosim/{run}/probe", b"x") is not None
                forged = make_cmd(run=run, step=0, throttle=4.0)
                for _ in range(20):
                    intruder.put(bus.key_cmd(run, "av0"), bus.encode(forged))
                intruder.put(f"cosim/{run}/probe", b"flush")  # sent after the forged commands, same link
                assert receive(other, 5.0), "the intruder's link went away"
                assert cmds.try_recv() is None, "a denied command was delivered"
            wait_alive(sim, run, ["av0"], timeout=30)
            pub.put(bus.encode(make_obs(run=run, step=0)))
            got = receive(cmds, 10.0)
            assert got, "the trusted controller's command did not arrive"
            cmd = bus.decode(got[0].payload.to_bytes(), bus.Command)
            assert cmd.step == 0 and cmd.throttle != forged.throttle
        finally:
            token.undeclare()
            rc = proc.wait(timeout=20)
    assert rc == 0, proc.stderr.read()


def test_access_control_by_interface_on_loopback(tmp_path, certs, tls_endpoint):
    """``subjects[].interfaces = ["lo"]`` matches every loopback peer: all commands denied."""
    acl = deny_put_on_commands([])
    acl["subjects"] = [{"id": "untrusted", "interfaces": ["lo"]}]
    server = tls_config(tmp_path / "sim.json5", certs, listen=tls_endpoint, cert="sim", mtls=True, acl=acl)
    client = tls_config(tmp_path / "ctl.json5", certs, connect=tls_endpoint, cert="controller", mtls=True)
    with open_conf(server) as sim:
        cmds = sim.declare_subscriber(CMD_KEYS, zenoh.handlers.FifoChannel(64))
        other = sim.declare_subscriber("cosim/r/probe", zenoh.handlers.FifoChannel(64))
        with open_conf(client) as ctl:
            assert put_until_received(ctl, other, "cosim/r/probe", b"x") is not None
            ctl.put(bus.key_cmd("r", "av0"), bus.encode(make_cmd()))
            ctl.put("cosim/r/probe", b"flush")
            assert receive(other, 5.0)
            assert cmds.try_recv() is None
