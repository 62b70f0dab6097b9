"""TLS and mutual TLS on loopback: the run's router on a tls/ endpoint carries messages to clients that show a
certificate of the run's CA, with user/password and the access control still on top; a client with another run's
certificate, or none, is refused; each bad certificate file is a one-line error before Zenoh is opened."""

from __future__ import annotations

import datetime
import json
import re
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from swarm.fabric import client_config, open_client, open_session, router_config, zenoh_config
from swarm.fabric.acl import access_control, run_grants
from swarm.fabric.credentials import dictionary_file, ensure_credentials, load_credentials
from swarm.fabric.keyspace import obs_key
from swarm.fabric.tls import (
    ROUTER_ROLE,
    TlsFiles,
    certificate_pem,
    check_files,
    ensure_tls,
    issue,
    key_pem,
    listen_settings,
    make_ca,
    role_files,
    tls_dir,
    write_private,
)
from tests.fabric.router_harness import (
    ROOT,
    flush,
    free_port,
    outbound_publisher,
    probe,
    subscribe,
    wait_matched,
)

RUN = "t1"


def _load_ca(creds: Path):
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    folder = tls_dir(creds)
    key = serialization.load_pem_private_key((folder / "ca.key").read_bytes(), password=None)
    return key, x509.load_pem_x509_certificate((folder / "ca.pem").read_bytes())


def test_generated_files_are_the_owners_alone_and_each_role_has_its_certificate(tmp_path):
    creds = tmp_path / "creds"
    ensure_tls(creds, RUN, ["world", "uav0", "recorder"], ["10.1.2.3"])
    folder = tls_dir(creds)
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    names = {p.name for p in folder.iterdir() if not p.name.startswith(".")}
    assert names == {"ca.pem", "ca.key", *(f"{r}.{e}" for r in ("world", "uav0", "recorder", "router")
                                            for e in ("pem", "key"))}
    assert all(stat.S_IMODE((folder / n).stat().st_mode) == 0o600 for n in names)
    for role in ("world", "uav0", "recorder"):
        check_files(role_files(creds, role), RUN)
    check_files(role_files(creds, ROUTER_ROLE), RUN, server_names=("localhost", "127.0.0.1", "10.1.2.3"))
    before = (folder / "uav0.pem").read_bytes()
    ensure_tls(creds, RUN, ["world", "uav0", "recorder"], ["10.1.2.3"])  # kept as they are
    assert (folder / "uav0.pem").read_bytes() == before


def test_an_mtls_link_carries_messages_and_the_access_control_still_holds(start_router):
    router = start_router(protocol="tls")
    assert f"listen={router.endpoint}" in router.ready_line and router.endpoint.startswith("tls/127.0.0.1:")
    with router.session("world") as world, router.session("uav0") as uav0, router.session("uav1") as uav1:
        own = subscribe(uav0, obs_key(RUN, 0))
        other = probe(uav1, obs_key(RUN, 0))  # uav1 may not read uav0's frames, TLS or not
        publisher = outbound_publisher(world, obs_key(RUN, 0))
        wait_matched(publisher)
        publisher.put(b"frame over mutual TLS")
        assert own.next() == (obs_key(RUN, 0), b"frame over mutual TLS")
        flush(publisher, obs_key(RUN, 0), own)
        assert other.keys() == set()


def test_a_server_only_tls_link_carries_messages_and_the_runs_router_refuses_a_client_without_certificate(tmp_path):
    creds = tmp_path / "creds"
    grants = run_grants(RUN, 1)
    ensure_credentials(creds, RUN, [g.role for g in grants])
    ensure_tls(creds, RUN, [g.role for g in grants])
    endpoint = f"tls/localhost:{free_port()}"
    settings = router_config(listen=[endpoint], dictionary_file=dictionary_file(creds),
                             access_control=access_control(grants), tls=role_files(creds, ROUTER_ROLE))
    assert settings["transport"]["link"]["tls"]["enable_mtls"] is True
    plain = json.loads(json.dumps(settings))
    plain["transport"]["link"]["tls"] = {k: v for k, v in listen_settings(role_files(creds, ROUTER_ROLE)).items()
                                         if k != "enable_mtls"} | {"enable_mtls": False}
    client = client_config(connect=[endpoint], credentials=load_credentials(creds, "uav0", RUN))
    client["transport"]["link"] = {"tls": {"root_ca_certificate": str(role_files(creds, "uav0").ca)}}

    # Server authentication only: the client checks the router's certificate and shows none of its own.
    with zenoh.open(zenoh_config(plain)) as router, open_client(client) as uav0:
        got = subscribe(uav0, obs_key(RUN, 0))
        publisher = outbound_publisher(router, obs_key(RUN, 0))
        wait_matched(publisher)
        publisher.put(b"frame over TLS")
        assert got.next() == (obs_key(RUN, 0), b"frame over TLS")
    # The run's router requires a client certificate: the same client is refused.
    with zenoh.open(zenoh_config(settings)), pytest.raises(ConnectionError, match="accepted the session.*TLS"):
        open_client(client).close()


def test_a_client_with_another_runs_certificate_is_refused(start_router, tmp_path):
    router = start_router(protocol="tls")
    other = tmp_path / "other"  # another launch of a run of the same name: its own CA
    ensure_tls(other, RUN, ["uav0"])
    credentials = load_credentials(router.creds_dir, "uav0", RUN)  # the right password: only TLS refuses it
    mine, theirs = role_files(router.creds_dir, "uav0"), role_files(other, "uav0")

    # Checked first: a certificate not of the CA this side trusts is a one-line error before Zenoh opens.
    foreign = TlsFiles("uav0", mine.ca, theirs.certificate, theirs.key)
    with pytest.raises(ValueError, match=r"is not signed by the CA in .*ca\.pem: a certificate of another run"):
        check_files(foreign, RUN)
    # Past the check (the other run's files trusting this run's CA), the router itself refuses the certificate.
    with pytest.raises(ConnectionError, match="accepted the session"):
        open_client(client_config(connect=[router.endpoint], credentials=credentials, tls=foreign)).close()
    # All of the other run's files (its CA too): this side also refuses the router's certificate.
    with pytest.raises(ConnectionError, match="accepted the session"):
        open_client(client_config(connect=[router.endpoint], credentials=credentials, tls=theirs)).close()
    # Its own certificate with a wrong password: user/password still applies on top of TLS.
    wrong = type(credentials)(RUN, "uav0", "uav0", "not-the-password")
    with pytest.raises(ConnectionError, match="accepted the session"):
        open_client(client_config(connect=[router.endpoint], credentials=wrong, tls=mine)).close()
    with open_session("uav0", RUN, [router.endpoint], router.creds_dir):
        pass  # and the right files open


def _bad_files(case: str, creds: Path, tmp_path: Path) -> None:
    """Spoil ``creds``'s uav0 files as ``case`` says."""
    folder = tls_dir(creds)
    if case == "another run":
        ensure_tls(tmp_path / "other", "t2", ["uav0"])
        for ext in ("pem", "key"):
            shutil.copy(tls_dir(tmp_path / "other") / f"uav0.{ext}", folder / f"uav0.{ext}")
    elif case == "another CA":
        ensure_tls(tmp_path / "other", RUN, ["uav0"])
        for ext in ("pem", "key"):
            shutil.copy(tls_dir(tmp_path / "other") / f"uav0.{ext}", folder / f"uav0.{ext}")
    elif case == "wrong CA":
        ensure_tls(tmp_path / "other", "t2", ["uav0"])
        shutil.copy(tls_dir(tmp_path / "other") / "ca.pem", folder / "ca.pem")
    elif case == "expired":
        ca_key, ca_cert = _load_ca(creds)
        now = datetime.datetime.now(datetime.UTC)
        key, cert = issue(ca_key, ca_cert, RUN, "uav0", not_before=now - datetime.timedelta(days=30),
                          not_after=now - datetime.timedelta(days=1))
        write_private(folder / "uav0.key", key_pem(key))
        write_private(folder / "uav0.pem", certificate_pem(cert))
    elif case == "missing key":
        (folder / "uav0.key").unlink()
    elif case == "another key":
        shutil.copy(folder / "world.key", folder / "uav0.key")
    elif case == "key readable by others":
        (folder / "uav0.key").chmod(0o644)
    elif case == "not a certificate":
        (folder / "uav0.pem").write_text("hello\n")
    else:
        raise AssertionError(case)


BAD_CERTIFICATES = {
    "another run": r"the certificate \S+/uav0\.pem \(uav0\) is of run 't2', not of run 't1'",
    "another CA": r"the certificate \S+/uav0\.pem \(uav0\) is not signed by the CA in \S+/ca\.pem: a certificate of "
                  "another run, or the wrong CA",
    "wrong CA": r"the CA certificate \S+/ca\.pem is of run 't2', not of run 't1': the wrong CA",
    "expired": r"the certificate of uav0 \S+/uav0\.pem expired on \d{4}-\d\d-\d\d \d\d:\d\d:\d\d UTC",
    "missing key": r"no private key at \S+/uav0\.key for the certificate \S+/uav0\.pem \(uav0\)",
    "another key": r"the key \S+/uav0\.key is not the key of the certificate \S+/uav0\.pem \(uav0\)",
    "key readable by others": r"the private key \S+/uav0\.key is readable by others \(mode -rw-r--r--\); run: "
                              "chmod 600",
    "not a certificate": r"\S+/uav0\.pem \(the certificate of uav0\) holds no PEM certificate",
}


@pytest.mark.parametrize("case", sorted(BAD_CERTIFICATES))
def test_each_bad_certificate_is_a_one_line_error_before_zenoh_opens(tmp_path, case):
    creds = tmp_path / "creds"
    ensure_credentials(creds, RUN, ["world", "uav0"])
    ensure_tls(creds, RUN, ["world", "uav0"])
    _bad_files(case, creds, tmp_path)
    # No router anywhere: the command fails on its files, before it would try to connect.
    command = [sys.executable, "-m", "swarm.cli", "agent", "--uav", "0", "--run", RUN, "--mode", "fly",
               "--creds-dir", str(creds), "--tls", "--connect", f"tls/127.0.0.1:{free_port()}"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm agent: error: "), done.stderr
    assert re.search(BAD_CERTIFICATES[case], lines[0]), lines[0]


def test_tls_refuses_a_plain_endpoint_and_a_router_certificate_not_naming_its_host(tmp_path):
    command = [sys.executable, "-m", "swarm.cli", "agent", "--uav", "0", "--run", RUN, "--mode", "fly",
               "--creds-dir", str(tmp_path), "--tls", "--connect", "tcp/127.0.0.1:7447"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2
    assert done.stderr.strip() == ("swarm agent: error: --tls: --connect tcp/127.0.0.1:7447 is not a TLS endpoint: "
                                   "give tls/127.0.0.1:7447")

    # Bring your own: a router certificate naming localhost only, listening on 127.0.0.1.
    ca_key, ca_cert = make_ca(RUN)
    key, cert = issue(ca_key, ca_cert, RUN, "localhost")
    own = tmp_path / "own"
    own.mkdir()
    write_private(own / "ca.pem", certificate_pem(ca_cert))
    write_private(own / "router.pem", certificate_pem(cert))
    write_private(own / "router.key", key_pem(key))
    creds = tmp_path / "creds"
    creds.mkdir()
    (creds / "tls.toml").write_text(f'ca = "{own / "ca.pem"}"\n[router]\ncertificate = "../own/router.pem"\n'
                                    'key = "../own/router.key"\n')
    port = free_port()
    command = [sys.executable, "-m", "swarm.cli", "router", "--run", RUN, "--agents", "1", "--creds-dir", str(creds),
               "--tls", "--listen", f"tls/127.0.0.1:{port}"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip().splitlines() == [
        f"swarm router: error: the certificate {own / 'router.pem'} (router) does not name 127.0.0.1, the host it "
        "listens on: clients connecting to tls/127.0.0.1:PORT would refuse it (its subjectAltName must carry that "
        "name)"
    ]
    assert not (creds / "tls").exists()  # nothing is generated beside one's own certificates


def test_bring_your_own_certificates_from_a_paths_file(start_router, tmp_path):
    """tls.toml names each role's files anywhere (relative to it); the router and the clients use those."""
    made = tmp_path / "made"
    ensure_tls(made, RUN, ["world", "uav0", "uav1", "recorder"])
    creds = tmp_path / "creds"
    creds.mkdir()
    sections = "".join(f'[{role}]\ncertificate = "../made/tls/{role}.pem"\nkey = "../made/tls/{role}.key"\n'
                       for role in ("router", "world", "uav0", "uav1", "recorder"))
    (creds / "tls.toml").write_text(f'ca = "{tls_dir(made) / "ca.pem"}"\n{sections}')
    router = start_router(creds_dir=creds, protocol="tls")
    assert not (creds / "tls").exists()
    assert role_files(creds, "uav0").certificate == tmp_path / "made" / "tls" / "uav0.pem"
    with router.session("world") as world, router.session("uav0") as uav0:
        got = subscribe(uav0, obs_key(RUN, 0))
        publisher = outbound_publisher(world, obs_key(RUN, 0))
        wait_matched(publisher)
        publisher.put(b"own certificates")
        assert got.next() == (obs_key(RUN, 0), b"own certificates")
    with pytest.raises(ValueError, match=r"has no \[central\] section"):
        role_files(creds, "central")
