"""`spikeloop secure-config OUTDIR`: the secure profile, one Zenoh config per node.

Three layers, each enough to stop a stranger on its own:

* TLS with a private CA generated here: every node has its own certificate,
  valid for ``localhost``, ``127.0.0.1`` and ``--host`` (the name or address
  the other hosts reach the plant at), and with mutual TLS a session without a
  certificate of this CA cannot open a link.
* user/password authentication (``transport/auth/usrpwd``): a node opening a
  link must log in with its own password, checked by the plant against
  ``users.txt``.
* access control, in every node's session, default deny.  A subject is the
  common name of the peer's certificate (``plant``, ``controller``,
  ``recorder``): with mutual TLS both ends of a link know it, whereas a
  usrpwd login is only seen by the listening end.  Anyone of this CA may
  subscribe, query and declare liveliness under the prefix, but the plant
  accepts puts only from their owner: ``<prefix>/controller/**`` from the
  controller, ``<prefix>/plant/**`` from nobody but itself,
  ``<prefix>/recorder/**`` from the recorder, ``<prefix>/events`` from any of
  them.  Zenoh judges a put on the receiving session, so the plant's own
  config is what keeps currents from anyone but the controller out.

The plant listens on ``tls/HOST:PORT`` (every interface when ``--host`` is
not loopback); the controller and the recorder are Zenoh clients of it: they
listen on nothing, and the plant routes between them, forwarding only the
puts its rules admitted, which is why they take every put under the prefix
that comes from the plant.  A host other than the plant's needs ``ca.pem``
and its own node's three files, at the path they were written to.  Run::

    spikeloop secure-config secure/ --prefix demo
    spikeloop plant --zenoh-config secure/plant.json5 --prefix demo --config paper-n15
    spikeloop controller --zenoh-config secure/controller.json5 --prefix demo
    spikeloop recorder --zenoh-config secure/recorder.json5 --prefix demo --out recordings/demo.mcap

The files hold secrets (private keys, passwords): OUTDIR is created mode 0700
and every file in it 0600.  Credentials already in OUTDIR are never replaced
without ``--force``, and the options are checked before anything is created.  The plant enforces amplitude bounds and V_ctrl
membership (spikeloop.safety) whatever the bus lets through.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import ipaddress
import json
import os
import re
import secrets
import sys
from pathlib import Path

from spikeloop.messages import DEFAULT_PREFIX, Keys, NodeName
from spikeloop.nodes import runtime

NODES = (NodeName.PLANT, NodeName.CONTROLLER, NodeName.RECORDER)
DEFAULT_PORT = 7447
DEFAULT_HOST = "127.0.0.1"
# A host name: dot-separated labels of letters, digits and inner hyphens.
_HOSTNAME = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")
# Everything a session does besides putting data: these are allowed to every
# authenticated node under the prefix, in both directions.
_NON_PUT = [
    "declare_subscriber", "declare_queryable", "query", "reply",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
]


def _write(path: Path, data: bytes) -> None:
    """Write `data` to `path` with mode 0600, also when the file was there before with another mode."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o600)
    try:
        os.fchmod(fd, 0o600)  # O_CREAT's mode only applies to a new file
        os.write(fd, data)
    finally:
        os.close(fd)


def file_names() -> list[str]:
    """Every file generate() writes into OUTDIR."""
    return ["ca.pem", "users.txt"] + [f"{n}{ext}" for n in NODES for ext in (".pem", ".key", ".json5")]


def host_address(host: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    """--host as an IP address, or None for a host name; ValueError for neither."""
    try:
        return ipaddress.ip_address(host)
    except ValueError:
        if _HOSTNAME.fullmatch(host):
            return None
    raise ValueError(f"--host {host!r}: expected a host name or an IP address")


def _in_locator(host: str) -> str:
    addr = host_address(host)
    return f"[{host}]" if addr is not None and addr.version == 6 else host


def plant_listen(host: str, port: int) -> str:
    """Where the plant listens: loopback for a loopback --host, else every interface (a name may
    resolve to another of the host's addresses than the one others dial)."""
    addr = host_address(host)
    if host == "localhost" or (addr is not None and addr.is_loopback):
        return f"tls/{_in_locator(host)}:{port}"
    return f"tls/{'[::]' if addr is not None and addr.version == 6 else '0.0.0.0'}:{port}"


def check_options(out: Path, prefix: str, port: int, valid_days: int, force: bool, host: str = DEFAULT_HOST) -> None:
    """Everything generate() needs, checked before it creates anything (ValueError, one line)."""
    Keys(prefix)  # a bad prefix fails here, not in three nodes later
    if not 1 <= port <= 65535:
        raise ValueError(f"--port must be in 1..65535, got {port}")
    host_address(host)
    if valid_days < 1:
        raise ValueError(f"--days must be >= 1, got {valid_days}")
    try:
        if (_dt.datetime.now(_dt.timezone.utc) + _dt.timedelta(days=valid_days)).year > 9999:
            raise OverflowError
    except OverflowError:
        raise ValueError(f"--days {valid_days} reaches past the year 9999") from None
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out} exists and is not a folder")
    there = [n for n in file_names() if (out / n).exists() or (out / n).is_symlink()]
    if there and not force:
        raise ValueError(
            f"{out} already holds credentials ({', '.join(there)}); refusing to replace them without --force"
        )


def _certificates(out: Path, valid_days: int, host: str) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = _dt.datetime.now(_dt.timezone.utc)
    start, end = now - _dt.timedelta(minutes=5), now + _dt.timedelta(days=valid_days)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "spikeloop"), x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write_key(path: Path, key) -> None:
        _write(path, key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        ))

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = name("spikeloop CA")
    ca = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False, False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(out / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    names: list[x509.GeneralName] = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    addr = host_address(host)
    extra = x509.IPAddress(addr) if addr is not None else x509.DNSName(host)
    if extra not in names:
        names.append(extra)
    for node in NODES:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder().subject_name(name(node)).issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            # rustls checks the name it dialled against the SANs, the CN is not looked at.
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write(out / f"{node}.pem", cert.public_bytes(serialization.Encoding.PEM))
        write_key(out / f"{node}.key", key)


def access_control(prefix: str, node: str = NodeName.PLANT) -> dict:
    """`node`'s rules.  The plant's admit each node's puts on its own keys only; the others, its
    clients, also take every put under the prefix from the plant, which forwards them only what
    its rules admitted."""
    keys = Keys(prefix)
    everyone = "authenticated"
    relayed = node != NodeName.PLANT
    rules = [
        {"id": "declare", "permission": "allow", "flows": ["ingress", "egress"], "messages": _NON_PUT,
         "key_exprs": [keys.all]},
        # A session's own puts leave it freely: the receiver judges them.
        {"id": "send", "permission": "allow", "flows": ["egress"], "messages": ["put", "delete"], "key_exprs": [keys.all]},
        {"id": "events", "permission": "allow", "flows": ["ingress"], "messages": ["put"], "key_exprs": [keys.events]},
    ] + [
        {"id": f"{owner}-puts", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [keys.node_all(owner)]}
        for owner in NODES
    ] + ([{"id": "relayed", "permission": "allow", "flows": ["ingress"], "messages": ["put", "delete"],
           "key_exprs": [keys.all]}] if relayed else [])
    subjects = [{"id": everyone, "cert_common_names": list(NODES)}] + [
        {"id": owner, "cert_common_names": [owner]} for owner in NODES
    ]
    policies = [{"rules": ["declare", "send", "events"], "subjects": [everyone]}] + [
        {"rules": [f"{owner}-puts"] + (["relayed"] if relayed and owner == NodeName.PLANT else []), "subjects": [owner]}
        for owner in NODES
    ]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def node_config(node: str, out: Path, prefix: str, port: int, password: str, host: str = DEFAULT_HOST) -> dict:
    plant = node == NodeName.PLANT
    if plant:
        endpoints = {"mode": "peer", "listen": {"endpoints": [plant_listen(host, port)]}, "connect": {"endpoints": []}}
        scouting = {"gossip": {"enabled": True, "autoconnect_strategy": runtime.GOSSIP_AUTOCONNECT}}
    else:
        # A client: it links to the plant only, from any host, and is dialled by no one.
        endpoints = {"mode": "client", "listen": {"endpoints": []},
                     "connect": {"endpoints": [f"tls/{_in_locator(host)}:{port}"]}}
        scouting = {}
    usrpwd = {"user": node, "password": password} | ({"dictionary_file": str(out / "users.txt")} if plant else {})
    return {
        **endpoints,
        "scouting": {"multicast": {"enabled": False}, **scouting},
        "transport": {
            "link": {
                # Only TLS links: a plain tcp/ endpoint in --listen / --connect is refused.
                "protocols": ["tls"],
                "tls": {
                    "root_ca_certificate": str(out / "ca.pem"),
                    **({"listen_certificate": str(out / f"{node}.pem"), "listen_private_key": str(out / f"{node}.key")}
                       if plant else {}),
                    "connect_certificate": str(out / f"{node}.pem"),
                    "connect_private_key": str(out / f"{node}.key"),
                    "enable_mtls": True,
                    "verify_name_on_connect": True,
                },
            },
            "auth": {"usrpwd": usrpwd},
        },
        "access_control": access_control(prefix, node),
    }


def generate(
    out: Path, prefix: str = DEFAULT_PREFIX, port: int = DEFAULT_PORT, valid_days: int = 365, force: bool = False,
    host: str = DEFAULT_HOST,
) -> dict[str, Path]:
    """Write the CA, certificates, users and one config per node into `out`; returns node -> config path.

    Credentials already in `out` are only replaced with `force`.
    """
    out = out.resolve()
    check_options(out, prefix, port, valid_days, force, host)
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    old = os.umask(0o077)
    try:
        _certificates(out, valid_days, host)
        passwords = {node: secrets.token_urlsafe(24) for node in NODES}
        _write(out / "users.txt", "".join(f"{n}:{p}\n" for n, p in passwords.items()).encode())
        paths = {}
        for node in NODES:
            path = out / f"{node}.json5"
            _write(path, (json.dumps(node_config(node, out, prefix, port, passwords[node], host), indent=2) + "\n").encode())
            paths[node] = path
    finally:
        os.umask(old)
    return paths


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("outdir", type=Path, help="folder for the CA, certificates, users and node configs")
    p.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix the access rules cover (default {DEFAULT_PREFIX})")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"the plant's TLS port (default {DEFAULT_PORT})")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"the plant's host name or address, as the other nodes' hosts reach it (default {DEFAULT_HOST})")
    p.add_argument("--days", type=int, default=365, help="certificate validity (default 365)")
    p.add_argument("--force", action="store_true", help="replace credentials already in OUTDIR (new CA, keys, passwords)")


def main(args: argparse.Namespace) -> int:
    try:
        paths = generate(args.outdir, args.prefix, args.port, args.days, args.force, args.host)
    except ValueError as exc:  # bad input or a refusal: exit 2, as the other commands
        print(f"spikeloop secure-config: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"spikeloop secure-config: {exc}", file=sys.stderr)
        return 1
    for node, path in paths.items():
        print(f"{node}: {path}")
    print(f"prefix {args.prefix}; plant listens on {plant_listen(args.host, args.port)}, the others connect to "
          f"tls/{_in_locator(args.host)}:{args.port}; start each node with --zenoh-config FILE")
    return 0


if __name__ == "__main__":
    from spikeloop.tools.cli import main as cli_main

    sys.exit(cli_main(["secure-config", *sys.argv[1:]]))
