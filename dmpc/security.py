"""A secure deployment of one run: a CA, a certificate per process and the Zenoh configs that use them.

    dmpc security init six_rooms --out secure/ --router-host 10.0.0.5 --run-id b1
    dmpc router --config secure/router.json5
    dmpc coordinator six_rooms --config secure/coordinator.json5 --run-id b1 ...

Every process is a client of one router over mutual TLS: the router refuses a link without a
certificate signed by the deployment's CA (no certificate, another CA, plain TCP). The common name
of a certificate is the process's identity (``router``, ``coordinator``, ``plant`` or a zone id) and
the router's access-control list, generated from the scenario and deny by default, lets each
identity put, subscribe, query and declare liveliness tokens only on the keys of its role. The
rules are generated from the very lists the processes declare from (:mod:`dmpc.messages.roles`):

- a zone puts its own ``zone/<id>/{temperature,cca,plan}``, declares its token ``zone/<id>/alive/*``,
  receives the coordinator's topics, its own forecast, the measurements, its neighbours'
  temperatures and tokens and the coordinator's tokens, sees the plant's tokens, and queries
  ``coordinator/register`` and ``coordinator/plant_state``;
- only the coordinator puts ``coordinator/{step,iteration}``, ``plant/trigger`` and ``run/control``,
  answers ``coordinator/register`` and ``coordinator/plant_state``, queries ``plant/history``, and
  may receive everything under the run's prefix (its recorder does);
- only the plant puts ``plant/measurement`` and ``plant/forecast/*``; it answers ``plant/history``
  and queries ``coordinator/plant_state`` (to resume after a restart);
- the dashboard (``dmpc dashboard``) only receives: what its page shows and the processes' tokens;
  it may put, query and declare nothing.

The ACL names the run's exact key prefix, ``dmpc/<scenario>/<run id>``: every process must be
started with the ``--run-id`` given to ``init`` (none given: the prefix is ``dmpc/<scenario>``).
A message the ACL denies is dropped by the router without an error to its sender.

Peers would open direct links that bypass the router's ACL: the client configs set mode client and
multicast scouting off, and the router config gossip off.
"""

from __future__ import annotations

import datetime as _dt
import ipaddress
import json
import os
import dataclasses
import functools
import operator
import re
import shlex
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from .messages import BusKeys
from .messages.keys import ID_PATTERN
from .messages.roles import Role, run_roles
from .runtime import run_prefix
from .scenarios.schema import Scenario

ROUTER, COORDINATOR, PLANT, DASHBOARD = "router", "coordinator", "plant", "dashboard"
ROLES = (ROUTER, COORDINATOR, PLANT, DASHBOARD)
DEFAULT_PORT = 7447
DEFAULT_LISTEN = f"tls/0.0.0.0:{DEFAULT_PORT}"
CA_DAYS = 3650
CERT_DAYS = 825
CA_NAME = "ca"


# -- certificates ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Issued:
    """A private key and its certificate."""

    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


def _name(common_name: str, organisation: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, organisation), x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def make_ca(organisation: str, days: int = CA_DAYS) -> Issued:
    """A self-signed certificate authority (EC P-256) for one deployment."""
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"{organisation} CA", organisation)
    now = _dt.datetime.now(_dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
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
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Issued(key, cert)


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def issue(ca: Issued, common_name: str, hosts: tuple[str, ...] = (), days: int = CERT_DAYS) -> Issued:
    """A key and a certificate signed by ``ca`` whose common name is ``common_name`` (the identity the
    router's ACL sees); ``hosts``: the DNS names and IP addresses a server certificate is valid for."""
    key = ec.generate_private_key(ec.SECP256R1())
    organisation = ca.cert.subject.get_attributes_for_oid(NameOID.ORGANIZATION_NAME)[0].value
    now = _dt.datetime.now(_dt.UTC)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common_name, organisation))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _dt.timedelta(minutes=5))
        .not_valid_after(now + _dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=False,
                crl_sign=False,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    if hosts:
        builder = builder.add_extension(x509.SubjectAlternativeName([_san(h) for h in dict.fromkeys(hosts)]), critical=False)
    return Issued(key, builder.sign(ca.key, hashes.SHA256()))


def write_private_key(path: Path, key: ec.EllipticCurvePrivateKey) -> None:
    """The key as unencrypted PKCS#8 PEM, readable by its owner only (0600 from the start)."""
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    if path.exists():
        path.unlink()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def write_certificate(path: Path, cert: x509.Certificate) -> None:
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


# -- access control ----------------------------------------------------------------------------


def _rule(rule_id: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def role_rules(role: Role, keys: BusKeys) -> list[dict]:
    """The rules that let ``role.identity`` declare what ``role`` lists, and nothing more: each list of
    :class:`~dmpc.messages.roles.Role` gives the key expressions of the rules that what it declares
    needs (see :func:`access_control`). Rule ids are ``<identity>-<what>``."""
    tokens_seen = tuple(dict.fromkeys(role.watches + role.liveliness_queries))
    wanted = [
        ("put", "ingress", ["put"], role.publishes),
        # its publishers learn which subscriptions exist (the key layout is no secret)
        ("matching", "egress", ["declare_subscriber"], (keys.everything(),) if role.publishes else ()),
        ("subscribe", "ingress", ["declare_subscriber"], role.subscribes),
        ("receive", "egress", ["put"], role.subscribes),
        ("token", "ingress", ["liveliness_token"], role.tokens),
        ("watch", "ingress", ["declare_liveliness_subscriber"], role.watches),
        ("see", "ingress", ["liveliness_query"], role.liveliness_queries),
        ("see-tokens", "egress", ["liveliness_token"], tokens_seen),
        ("serve", "ingress", ["declare_queryable", "reply"], role.serves),
        ("serve-queries", "egress", ["query"], role.serves),
        ("ask", "ingress", ["query"], role.queries),
        ("ask-replies", "egress", ["reply"], role.queries),
    ]
    return [_rule(f"{role.identity}-{what}", flow, messages, list(key_exprs)) for what, flow, messages, key_exprs in wanted if key_exprs]


def host_roles(roles: list[Role], hosts: Mapping[str, list[str]]) -> list[Role]:
    """``roles`` with the zones of each zone host (identity -> its zones) as one role of the host's
    identity: every declaration of its zones, and no other zone's."""
    hosted = {zone: host for host, zones in hosts.items() for zone in zones}
    by_zone = {role.identity: role for role in roles if role.identity in hosted}
    merged = [
        dataclasses.replace(functools.reduce(operator.add, (by_zone[zone] for zone in zones)), identity=host, role="zone_host") for host, zones in hosts.items()
    ]
    return [role for role in roles if role.identity not in hosted] + merged


def access_control(scenario: Scenario, keys: BusKeys, hosts: Mapping[str, list[str]] | None = None) -> dict:
    """The router's ``access_control`` section: deny by default, one policy per identity, generated
    from the lists of :mod:`dmpc.messages.roles` that the processes declare from
    (:func:`role_rules`): the coordinator (with its recorder), the plant and every room of the
    scenario (its neighbours from the scenario), or for the rooms of a zone host (``hosts``: its
    identity -> its zones) one policy of the host's that grants its zones' declarations.

    Flows are seen from the router: ``ingress`` is what a client sends it, ``egress`` what it
    forwards to a client. As measured with zenoh 1.10: receiving a put needs the subscriber's
    declaration allowed (ingress ``declare_subscriber``, on a key expression the rule includes, not
    merely intersects) and the put's delivery (egress ``put``); a liveliness subscriber needs ingress
    ``declare_liveliness_subscriber`` and egress ``liveliness_token`` (declarations and undeclarations
    alike; its history too), ``liveliness().get`` ingress ``liveliness_query`` and egress
    ``liveliness_token``; a token needs ingress ``liveliness_token``. A query needs ingress ``query``
    and egress ``reply`` for the asker, ingress ``declare_queryable`` and ``reply`` and egress
    ``query`` for the answerer.

    A declared publisher (``session.declare_publisher``) sends only while it knows a matching
    subscriber, and it learns of one only through the subscriber's declaration forwarded to it
    (egress ``declare_subscriber``), again only when the rule includes the subscriber's key
    expression (``zone/*/cca``, the recorder's ``<prefix>/**``): without it, its puts, and the
    session's own ``put`` on the same key, never leave the process. So every identity that publishes
    may learn which subscriptions exist under the prefix (egress ``declare_subscriber`` on
    ``<prefix>/**``): the key layout is no secret, and what a process may send or receive stays
    governed by the ``put`` rules.
    """
    roles = host_roles(run_roles(keys, {zone: scenario.neighbours_of(zone) for zone in scenario.room_ids}), hosts or {})
    rules: list[dict] = []
    policies: list[dict] = []
    for role in roles:
        allowed = role_rules(role, keys)
        rules += allowed
        policies.append({"id": role.identity, "rules": [r["id"] for r in allowed], "subjects": [role.identity]})
    subjects = [{"id": role.identity, "cert_common_names": [role.identity]} for role in roles]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


# -- Zenoh configs -----------------------------------------------------------------------------


def router_config(scenario: Scenario, keys: BusKeys, cert_dir: str, listen: str = DEFAULT_LISTEN, hosts: Mapping[str, list[str]] | None = None) -> dict:
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "listen_certificate": f"{cert_dir}/{ROUTER}.pem",
                    "listen_private_key": f"{cert_dir}/{ROUTER}.key",
                    "root_ca_certificate": f"{cert_dir}/{CA_NAME}.pem",
                    "enable_mtls": True,
                },
                "tx": {"lease": 10000, "keep_alive": 4},
            }
        },
        "access_control": access_control(scenario, keys, hosts),
    }


def client_config(identity: str, cert_dir: str, router_endpoint: str) -> dict:
    return {
        "mode": "client",
        # -1: a process started before its router waits for it
        "connect": {"endpoints": [router_endpoint], "timeout_ms": -1},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {
                "tls": {
                    "root_ca_certificate": f"{cert_dir}/{CA_NAME}.pem",
                    "enable_mtls": True,
                    "connect_certificate": f"{cert_dir}/{identity}.pem",
                    "connect_private_key": f"{cert_dir}/{identity}.key",
                }
            }
        },
    }


def _write_json5(path: Path, header: str, config: dict) -> None:
    comment = "".join(f"// {line}\n" if line else "//\n" for line in header.splitlines())
    path.write_text(comment + json.dumps(config, indent=2) + "\n")


# -- init --------------------------------------------------------------------------------------


@dataclass
class Deployment:
    """What :func:`init` wrote and how to start each process with it."""

    out_dir: Path
    prefix: str
    run_id: str | None
    identities: list[str]
    files: list[Path] = field(default_factory=list)
    commands: dict[str, list[str]] = field(default_factory=dict)
    """identity -> the command line that starts its process"""
    observers: dict[str, list[str]] = field(default_factory=dict)
    """identity -> the command line of a process that watches the run and takes no part in it (the dashboard)"""

    def summary(self) -> str:
        lines = [f"secure deployment of {self.prefix} in {self.out_dir}:"]
        lines += [f"  {f.name}{'  (private key, 0600)' if f.suffix == '.key' else ''}" for f in self.files]
        lines += ["", f"{CA_NAME}.key signs certificates only: no process needs it; keep it off the machines"]
        lines += ["", "start each process with its own config (copy ca.pem and the process's .pem, .key and .json5 to its machine):"]
        lines += [f"  {shlex.join(command)}" for command in self.commands.values()]
        lines += ["", "to watch the run in a browser (needs dmpc[dashboard]; its identity may only subscribe):"]
        lines += [f"  {shlex.join(command)}" for command in self.observers.values()]
        lines += [
            "",
            f"every process must use --run-id {self.run_id}: the ACL names the prefix {self.prefix} exactly"
            if self.run_id
            else f"start no process with --run-id: the ACL names the prefix {self.prefix} exactly",
        ]
        return "\n".join(lines)


def zone_host_identities(scenario: Scenario, zones_per_host: int) -> dict[str, list[str]]:
    """The zone hosts of a deployment with ``zones_per_host`` zones a process (none for 1): identity
    ``zonehost<n>`` -> its zones, runs of the scenario's rooms in order, as ``dmpc run --zones-per-process``."""
    if zones_per_host < 1:
        raise ValueError(f"--zones-per-host must be at least 1, got {zones_per_host}")
    if zones_per_host == 1:
        return {}
    rooms = list(scenario.room_ids)
    return {f"zonehost{n + 1}": rooms[i : i + zones_per_host] for n, i in enumerate(range(0, len(rooms), zones_per_host))}


def identities(scenario: Scenario, hosts: Mapping[str, list[str]] | None = None) -> list[str]:
    """The certificate common names of a scenario's processes: router, coordinator, plant, dashboard,
    each zone not in a zone host, each zone host (``hosts``: identity -> its zones)."""
    hosts = hosts or {}
    clashes = sorted((set(ROLES) | set(hosts)) & set(scenario.room_ids))
    if clashes:
        raise ValueError(f"room id(s) {', '.join(clashes)} clash with the process identities {', '.join([*ROLES, *hosts])}; rename the room(s)")
    hosted = {zone for zones in hosts.values() for zone in zones}
    return [*ROLES, *(room for room in scenario.room_ids if room not in hosted), *hosts]


def init(
    scenario: Scenario,
    out_dir: Path | str,
    router_hosts: tuple[str, ...] = (),
    run_id: str | None = None,
    listen: str | None = None,
    cert_dir: str | None = None,
    scenario_arg: str | None = None,
    force: bool = False,
    zones_per_host: int = 1,
) -> Deployment:
    """Write a CA, a key and certificate per process, ``router.json5`` and ``<identity>.json5`` per client.

    router_hosts: names or addresses the clients reach the router by (the router certificate holds
    them and localhost/127.0.0.1; the client configs connect to the first, default localhost).
    cert_dir: where the files will be on the machines, as the configs name them (default: out_dir, absolute).
    scenario_arg: how the printed commands name the scenario (default: its name).
    force: replace the files of an earlier ``init`` in ``out_dir`` (else ValueError: a new CA
    would lock out every process deployed with the old files).
    zones_per_host: zones per zone process (``dmpc zone --zone A --zone B ...``): each host gets one
    identity (``zonehost<n>``) whose certificate and ACL policy grant exactly its zones' keys.
    """
    if run_id is not None and not re.match(ID_PATTERN, run_id):
        raise ValueError(f"--run-id {run_id!r} does not match {ID_PATTERN}")
    listen = listen or DEFAULT_LISTEN
    if not listen.startswith("tls/") or ":" not in listen:
        raise ValueError(f"--listen {listen!r}: the secure router listens on a tls/<address>:<port> endpoint")
    zone_hosts = zone_host_identities(scenario, zones_per_host)
    names = identities(scenario, zone_hosts)
    out = Path(out_dir)
    if (out / f"{CA_NAME}.pem").exists() and not force:
        raise ValueError(f"{out} already holds a deployment ({CA_NAME}.pem); --force replaces it with a new CA")
    out.mkdir(parents=True, exist_ok=True)
    cert_dir = cert_dir or str(out.resolve())
    keys = BusKeys(run_prefix(scenario, run_id))
    port = listen.rsplit(":", 1)[1]
    host = router_hosts[0] if router_hosts else "localhost"
    router_endpoint = f"tls/[{host}]:{port}" if ":" in host else f"tls/{host}:{port}"
    deployment = Deployment(out, keys.prefix, run_id, names)

    ca = make_ca(f"dmpc {scenario.name}")
    write_private_key(out / f"{CA_NAME}.key", ca.key)
    write_certificate(out / f"{CA_NAME}.pem", ca.cert)
    deployment.files += [out / f"{CA_NAME}.key", out / f"{CA_NAME}.pem"]
    for identity in names:
        hosts = ("localhost", "127.0.0.1", *router_hosts) if identity == ROUTER else ()
        issued = issue(ca, identity, hosts)
        write_private_key(out / f"{identity}.key", issued.key)
        write_certificate(out / f"{identity}.pem", issued.cert)
        deployment.files += [out / f"{identity}.key", out / f"{identity}.pem"]

    header = (
        f"dmpc secure router for {keys.prefix}: mutual TLS with the CA in {CA_NAME}.pem and an access-control\n"
        f"list generated from scenario {scenario.name!r} (deny by default). Written by 'dmpc security init'.\n"
        "Start: dmpc router --config router.json5 (--listen overrides the endpoint)."
    )
    _write_json5(out / "router.json5", header, router_config(scenario, keys, cert_dir, listen, zone_hosts))
    deployment.files.append(out / "router.json5")
    for identity in names[1:]:
        header = f"dmpc client config of {identity!r} for {keys.prefix}: mutual TLS to the router at {router_endpoint}.\nWritten by 'dmpc security init'."
        _write_json5(out / f"{identity}.json5", header, client_config(identity, cert_dir, router_endpoint))
        deployment.files.append(out / f"{identity}.json5")

    scenario_word = scenario_arg or scenario.name
    run = ["--run-id", run_id] if run_id else []

    def config(identity: str) -> list[str]:
        return ["--config", f"{cert_dir}/{identity}.json5"]

    deployment.commands[ROUTER] = ["dmpc", "router", *config(ROUTER)]
    deployment.commands[COORDINATOR] = ["dmpc", "coordinator", scenario_word, *config(COORDINATOR), *run, "--out", f"runs/{scenario.name}-secure"]
    deployment.commands[PLANT] = ["dmpc", "plant", scenario_word, *config(PLANT), *run]
    hosted = {zone for zones in zone_hosts.values() for zone in zones}
    for zone in scenario.room_ids:
        if zone not in hosted:
            deployment.commands[zone] = ["dmpc", "zone", scenario_word, "--zone", zone, *config(zone), *run]
    for host, zones in zone_hosts.items():
        deployment.commands[host] = ["dmpc", "zone", scenario_word, *(a for zone in zones for a in ("--zone", zone)), *config(host), *run]
    deployment.observers[DASHBOARD] = ["dmpc", "dashboard", scenario_word, *config(DASHBOARD), *run]
    return deployment
