"""TLS and mutual TLS for every link of a run: a CA, one key and certificate per role, and Zenoh's TLS settings.

A link is TLS when its endpoint is ``tls/HOST:PORT``; the router then asks every client for a certificate
of the run's CA (mutual TLS), and each client checks that the router's certificate is of that CA and names
HOST. User/password authentication and the access control apply on top, exactly as on TCP.

Where a process finds its files, in its credentials folder (``--creds-dir``):

    <creds_dir>/tls.toml          bring your own: paths of the CA and of each role's certificate and key
                                  (absolute, or relative to the file); when it exists, nothing is generated
    <creds_dir>/tls/ca.pem        otherwise, generated with the credentials: the run's CA certificate,
    <creds_dir>/tls/ca.key        its key (only where certificates are made: the router's host),
    <creds_dir>/tls/<role>.pem    each role's certificate (subject O=swarm, OU=<run>, CN=<role>)
    <creds_dir>/tls/<role>.key    and key; "router" is the listening side (the world in a one-hop run)

The folder is mode 0700 and every file 0600. On several hosts each host is given the CA certificate and the
files of the roles it runs, never ``ca.key``.

Every file is checked before Zenoh is opened, each problem a one-line error: a missing file or key, a key
that is not the certificate's, a certificate expired or not yet valid, one made for another run, one not
signed by the CA the process trusts (a certificate of another run, or the wrong CA), a router certificate
that does not name the host it listens on.
"""

from __future__ import annotations

import datetime
import fcntl
import ipaddress
import os
import secrets
import socket
import stat
import tomllib
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric.ec import EllipticCurvePrivateKey

TLS_DIR = "tls"
PATHS_FILE = "tls.toml"
ROUTER_ROLE = "router"
"""The certificate the router listens with: the `swarm router` process's, or the world's when it is the router."""
ORGANIZATION = "swarm"
"""Subject O of the certificates made here; their OU is the run's name."""
DEFAULT_TLS_ENDPOINT = "tls/127.0.0.1:7447"
"""Where a router listens and clients connect with --tls unless told otherwise."""
VALID_DAYS = 365
"""How long a generated CA and certificate are valid; a role's certificate is made again (with the CA's key)
once it expires within RENEW_DAYS."""
RENEW_DAYS = 7
LOCAL_NAMES = ("localhost", "127.0.0.1", "::1")
"""Names every generated router certificate carries, so that loopback endpoints verify."""
_WILDCARDS = {"0.0.0.0", "::", "[::]", ""}


@dataclass(frozen=True)
class TlsFiles:
    """The files one process of ``role`` uses: the CA it trusts, its certificate (chain) and key."""

    role: str
    ca: Path
    certificate: Path
    key: Path


# --- endpoints --------------------------------------------------------------------------------------------


def is_tls(endpoint: str) -> bool:
    """Whether ``endpoint`` is a TLS locator (``tls/HOST:PORT``)."""
    return endpoint.split("/", 1)[0] == "tls"


def uses_tls(endpoints: Iterable[str]) -> bool:
    return any(is_tls(endpoint) for endpoint in endpoints)


def endpoint_host(endpoint: str) -> str:
    """HOST of ``PROTOCOL/HOST:PORT`` (IPv6 without its brackets), without Zenoh's ``?``/``#`` suffixes."""
    address = endpoint.split("/", 1)[-1].split("?", 1)[0].split("#", 1)[0]
    if address.startswith("["):
        return address[1:].split("]", 1)[0]
    return address.rsplit(":", 1)[0] if ":" in address else address


def require_tls(endpoints: Sequence[str], option: str) -> tuple[str, ...]:
    """``endpoints`` if they are all TLS; ValueError naming the first that is not (``option``: where it came from)."""
    for endpoint in endpoints:
        if not is_tls(endpoint):
            host_port = endpoint.split("/", 1)[-1]
            raise ValueError(f"--tls: {option} {endpoint} is not a TLS endpoint: give tls/{host_port}")
    return tuple(endpoints)


def tls_endpoints(endpoints: Sequence[str] | None, tls: bool, default: str, option: str) -> tuple[str, ...]:
    """The endpoints a command uses: those given (all TLS with ``tls``), else the default (its TLS form)."""
    if not endpoints:
        return (DEFAULT_TLS_ENDPOINT if tls else default,)
    return require_tls(endpoints, option) if tls else tuple(endpoints)


def listen_names(endpoints: Iterable[str]) -> tuple[str, ...]:
    """The host names a router listening on ``endpoints`` must carry in its certificate: the TLS endpoints'
    hosts, and for a wildcard address (0.0.0.0, ::) this host's name and addresses."""
    names: list[str] = []
    for endpoint in endpoints:
        if not is_tls(endpoint):
            continue
        host = endpoint_host(endpoint)
        names += _host_names() if host in _WILDCARDS else [host]
    return tuple(dict.fromkeys(names))


def _host_names() -> list[str]:
    names = [socket.gethostname(), socket.getfqdn()]
    try:
        import psutil

        for addresses in psutil.net_if_addrs().values():
            for address in addresses:
                if address.family in (socket.AF_INET, socket.AF_INET6):
                    names.append(address.address.split("%", 1)[0])
    except (ImportError, OSError):
        pass
    return [name for name in names if name]


# --- where the files are ----------------------------------------------------------------------------------


def tls_dir(creds_dir: Path) -> Path:
    return Path(creds_dir) / TLS_DIR


def paths_file(creds_dir: Path) -> Path:
    return Path(creds_dir) / PATHS_FILE


def role_files(creds_dir: Path, role: str) -> TlsFiles:
    """The TLS files of ``role``: from ``tls.toml`` if the credentials folder has one, else ``tls/``."""
    listed = paths_file(creds_dir)
    if listed.exists():
        return _listed_files(listed, role)
    folder = tls_dir(creds_dir)
    return TlsFiles(role, folder / "ca.pem", folder / f"{role}.pem", folder / f"{role}.key")


def _listed_files(path: Path, role: str) -> TlsFiles:
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path} is not a TLS paths file: {exc}") from None
    base = path.parent

    def where(value: Any, what: str) -> Path:
        if not isinstance(value, str) or not value:
            raise ValueError(f"{path}: {what} must be a path (a non-empty string), got {value!r}")
        return Path(os.path.normpath(base / Path(value).expanduser()))

    section = document.get(role)
    if not isinstance(section, dict):
        roles = sorted(k for k, v in document.items() if isinstance(v, dict))
        raise ValueError(f"{path} has no [{role}] section with this role's certificate and key "
                         f"(it has: {', '.join(roles) or 'none'})")
    ca = section.get("ca", document.get("ca"))
    if ca is None:
        raise ValueError(f"{path} names no CA: give ca = \"PATH\" at the top (or in [{role}])")
    return TlsFiles(role, where(ca, "ca"), where(section.get("certificate"), f"[{role}] certificate"),
                    where(section.get("key"), f"[{role}] key"))


# --- Zenoh settings ---------------------------------------------------------------------------------------


def listen_settings(files: TlsFiles) -> dict[str, Any]:
    """The router's ``transport/link/tls``: its certificate, and a client certificate of the CA required."""
    return {
        "root_ca_certificate": str(Path(files.ca).resolve()),
        "listen_private_key": str(Path(files.key).resolve()),
        "listen_certificate": str(Path(files.certificate).resolve()),
        "enable_mtls": True,
    }


def connect_settings(files: TlsFiles) -> dict[str, Any]:
    """A client's ``transport/link/tls``: the CA the router's certificate must be of, and its own certificate
    (``enable_mtls``: Zenoh sends a client certificate only with it)."""
    return {
        "root_ca_certificate": str(Path(files.ca).resolve()),
        "connect_private_key": str(Path(files.key).resolve()),
        "connect_certificate": str(Path(files.certificate).resolve()),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


# --- checks -----------------------------------------------------------------------------------------------


def check_files(files: TlsFiles, run: str | None, *, server_names: Sequence[str] = (),
                now: datetime.datetime | None = None) -> None:
    """Check a process's TLS files before Zenoh is opened; one-line FileNotFoundError or ValueError.

    ``run``: refuse a certificate made here for another run (None: no such check). ``server_names``: the
    listening side's host names, each of which its certificate must name (clients verify it against them).
    """
    from cryptography.x509 import verification

    now = now or datetime.datetime.now(datetime.UTC)
    role = files.role
    cas = _read_certificates(files.ca, f"the CA certificate that {role} trusts")
    chain = _read_certificates(files.certificate, f"the certificate of {role}")
    leaf = chain[0]
    key = _read_key(files.key, files.certificate, role)
    if _public_bytes(key.public_key()) != _public_bytes(leaf.public_key()):
        raise ValueError(f"the key {files.key} is not the key of the certificate {files.certificate} ({role})")
    _check_dates(leaf, files.certificate, f"the certificate of {role}", now)
    for ca in cas:
        _check_dates(ca, files.ca, "the CA certificate", now)
    if run is not None:
        made_for = _made_for_run(leaf)
        if made_for not in (None, run):
            raise ValueError(f"the certificate {files.certificate} ({role}) is of run {made_for!r}, not of run "
                             f"{run!r}: use this run's credentials folder")
        for ca in cas:
            if _made_for_run(ca) not in (None, run):
                raise ValueError(f"the CA certificate {files.ca} is of run {_made_for_run(ca)!r}, not of run "
                                 f"{run!r}: the wrong CA")
    if not _chains(chain, cas):
        raise ValueError(f"the certificate {files.certificate} ({role}) is not signed by the CA in {files.ca}: "
                         "a certificate of another run, or the wrong CA")
    for name in server_names:
        if not _names(leaf, name):
            raise ValueError(f"the certificate {files.certificate} ({role}) does not name {name}, the host it listens "
                             f"on: clients connecting to tls/{name}:PORT would refuse it (its subjectAltName must "
                             "carry that name)")
    store = verification.Store(cas)
    builder = verification.PolicyBuilder().store(store).time(now)
    try:
        if server_names:
            for name in server_names:
                builder.build_server_verifier(_subject(name)).verify(leaf, chain[1:])
        else:
            builder.build_client_verifier().verify(leaf, chain[1:])
    except verification.VerificationError as exc:
        names = ", ".join(server_names)
        detail = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ValueError(f"the certificate {files.certificate} ({role}) does not verify against {files.ca}"
                         f"{f' for {names}' if names else ''}: {detail}") from None


def _names(cert: x509.Certificate, name: str) -> bool:
    """Whether the certificate's subjectAltName carries ``name`` (a DNS name, a wildcard one, or an address)."""
    from cryptography import x509

    try:
        present = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except x509.ExtensionNotFound:
        return False
    try:
        return ipaddress.ip_address(name) in present.get_values_for_type(x509.IPAddress)
    except ValueError:
        pass
    wanted = name.lower().rstrip(".")
    for dns in present.get_values_for_type(x509.DNSName):
        dns = dns.lower().rstrip(".")
        if dns == wanted or (dns.startswith("*.") and wanted.partition(".")[2] == dns[2:]):
            return True
    return False


def _chains(chain: Sequence[x509.Certificate], cas: Sequence[x509.Certificate]) -> bool:
    """Whether each certificate of ``chain`` is signed by the next and the last by one of ``cas``."""
    for cert, issuer in zip(chain, chain[1:], strict=False):
        if not _issued_by(cert, issuer):
            return False
    return any(_issued_by(chain[-1], ca) for ca in cas)


def _subject(name: str) -> Any:
    from cryptography.x509 import verification

    try:
        return verification.IPAddress(ipaddress.ip_address(name))
    except ValueError:
        return verification.DNSName(name)


def _issued_by(cert: x509.Certificate, ca: x509.Certificate) -> bool:
    from cryptography.exceptions import InvalidSignature

    try:
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError):  # a bad signature, another issuer name, another key type
        return False
    return True


def _read_certificates(path: Path, what: str) -> list[x509.Certificate]:
    from cryptography import x509

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"no {what} at {path}") from None
    except OSError as exc:
        raise ValueError(f"cannot read {what} at {path}: {exc.strerror}") from None
    try:
        found = x509.load_pem_x509_certificates(data)
    except ValueError:
        found = []
    if not found:
        raise ValueError(f"{path} ({what}) holds no PEM certificate")
    return found


def _read_key(path: Path, certificate: Path, role: str) -> Any:
    from cryptography.hazmat.primitives import serialization

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"no private key at {path} for the certificate {certificate} ({role})") from None
    except OSError as exc:
        raise ValueError(f"cannot read the private key {path} ({role}): {exc.strerror}") from None
    mode = path.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"the private key {path} is readable by others (mode {stat.filemode(mode)}); run: "
                         f"chmod 600 {path}")
    try:
        return serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path} holds no unencrypted PEM private key ({role}): {exc}") from None


def _public_bytes(public_key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo)


def _check_dates(cert: x509.Certificate, path: Path, what: str, now: datetime.datetime) -> None:
    if cert.not_valid_after_utc <= now:
        raise ValueError(f"{what} {path} expired on {cert.not_valid_after_utc:%Y-%m-%d %H:%M:%S} UTC")
    if cert.not_valid_before_utc > now:
        raise ValueError(f"{what} {path} is not valid before {cert.not_valid_before_utc:%Y-%m-%d %H:%M:%S} UTC")


def _made_for_run(cert: x509.Certificate) -> str | None:
    """The run a certificate made here is of (subject O=swarm, OU=<run>); None for any other certificate."""
    from cryptography.x509.oid import NameOID

    organization = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)
    unit = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    if not organization or organization[0].value != ORGANIZATION or not unit:
        return None
    return str(unit[0].value)


def check_client(creds_dir: Path, role: str, run: str) -> TlsFiles:
    """The TLS files of a client ``role``, checked; one-line errors as `check_files`."""
    files = role_files(creds_dir, role)
    check_files(files, run)
    return files


def check_router(creds_dir: Path, run: str, listen: Sequence[str]) -> TlsFiles:
    """The router's TLS files, checked for the concrete hosts of its TLS ``listen`` endpoints."""
    files = role_files(creds_dir, ROUTER_ROLE)
    names = [endpoint_host(e) for e in listen if is_tls(e) and endpoint_host(e) not in _WILDCARDS]
    check_files(files, run, server_names=tuple(dict.fromkeys(names)))
    return files


# --- making them ------------------------------------------------------------------------------------------


def new_key() -> EllipticCurvePrivateKey:
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _name(run: str, common_name: str) -> x509.Name:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([
        x509.NameAttribute(NameOID.ORGANIZATION_NAME, ORGANIZATION),
        x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, run),
        x509.NameAttribute(NameOID.COMMON_NAME, common_name),
    ])


def make_ca(run: str, *, not_before: datetime.datetime | None = None,
            not_after: datetime.datetime | None = None) -> tuple[Any, x509.Certificate]:
    """A new CA for ``run``: its key and self-signed certificate."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = datetime.datetime.now(datetime.UTC)
    key = new_key()
    name = _name(run, f"swarm {run} CA")
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before or now - datetime.timedelta(hours=1))
        .not_valid_after(not_after or now + datetime.timedelta(days=VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def issue(ca_key: Any, ca_cert: x509.Certificate, run: str, role: str, names: Sequence[str] = (), *,
          not_before: datetime.datetime | None = None, not_after: datetime.datetime | None = None,
          key: Any = None) -> tuple[Any, x509.Certificate]:
    """A key and a certificate of ``role`` signed by the CA, for client and server use; ``names`` (DNS names or
    IP addresses) are what a router's certificate must name; a client's carries its role's name."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID

    now = datetime.datetime.now(datetime.UTC)
    key = key or new_key()
    alternative: list[x509.GeneralName] = []
    for name in dict.fromkeys([*names, role]):
        try:
            alternative.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alternative.append(x509.DNSName(name))
    cert = (
        x509.CertificateBuilder()
        .subject_name(_name(run, role))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(not_before or now - datetime.timedelta(hours=1))
        .not_valid_after(not_after or min(now + datetime.timedelta(days=VALID_DAYS), ca_cert.not_valid_after_utc))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(x509.SubjectAlternativeName(alternative), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    return key, cert


def key_pem(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def certificate_pem(cert: x509.Certificate) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def write_private(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data``, mode 0600 whatever the umask."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)


@contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """One process at a time makes a folder's certificates (two routers of a run starting together)."""
    fd = os.open(folder / ".lock", os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def ensure_tls(creds_dir: Path, run: str, roles: Iterable[str], router_names: Sequence[str] = ()) -> None:
    """Make what is missing of the run's CA and of each role's key and certificate (and the router's, naming
    ``router_names`` besides localhost); nothing when the folder has a ``tls.toml`` (bring your own).

    A certificate that is missing, expires within RENEW_DAYS, is not of the CA, or (the router's) lacks one of
    the names is made again, which needs the CA's key: without it, the checks say what is wrong.
    """
    from cryptography import x509

    if paths_file(creds_dir).exists():
        return
    folder = tls_dir(creds_dir)
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    with _locked(folder):
        ca_pem, ca_key_path = folder / "ca.pem", folder / "ca.key"
        if not ca_pem.exists():
            ca_key, ca_cert = make_ca(run)
            write_private(ca_key_path, key_pem(ca_key))
            write_private(ca_pem, certificate_pem(ca_cert))
        if not ca_key_path.exists():
            return  # a host given the CA certificate only: its files are checked, not made
        from cryptography.hazmat.primitives import serialization

        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate(ca_pem.read_bytes())
        wanted = {role: () for role in roles}
        wanted[ROUTER_ROLE] = tuple(dict.fromkeys([*LOCAL_NAMES, *router_names]))
        soon = datetime.datetime.now(datetime.UTC) + datetime.timedelta(days=RENEW_DAYS)
        for role, names in wanted.items():
            cert_path, key_path = folder / f"{role}.pem", folder / f"{role}.key"
            if key_path.exists() and cert_path.exists() and _still_good(cert_path, ca_cert, names, soon):
                continue
            key, cert = issue(ca_key, ca_cert, run, role, names)
            write_private(key_path, key_pem(key))
            write_private(cert_path, certificate_pem(cert))


def _still_good(cert_path: Path, ca_cert: x509.Certificate, names: Sequence[str], soon: datetime.datetime) -> bool:
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        present = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (ValueError, x509.ExtensionNotFound):
        return False
    carried = {str(n) for n in present.get_values_for_type(x509.DNSName)}
    carried |= {str(n) for n in present.get_values_for_type(x509.IPAddress)}
    return (_issued_by(cert, ca_cert) and cert.not_valid_after_utc > soon
            and all(str(_normal(name)) in carried for name in names))


def _normal(name: str) -> str:
    try:
        return str(ipaddress.ip_address(name))
    except ValueError:
        return name
