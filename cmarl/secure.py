"""The credentials and the access control of a secure run (`cmarl run --secure`,
`cmarl secure init`).

For one run id this writes, into one directory (mode 0700)::

    ca.pem                the run's CA certificate (its key is used once and never written)
    router/               the router's key and certificate, passwords (the usrpwd dictionary),
                          and zenoh.json5: listen over TLS with mutual TLS, usrpwd, and an
                          access_control section with default_permission "deny"
    env/ topology/ recorder/ observer/    one identity each (runtime/secure.py: identity.json,
                          key.pem, cert.pem, ca.pem)
    agents/agent-0/ ... agents/agent-<max-1>/    one identity per agent id; the folder is
                          also a pool that an agent takes a free identity from (compose)

The ACL gives every identity only the keys of its role (see ``acl``). Each rule's key expression
must include the key of the message or declaration it allows: Zenoh matches a rule only then.
Certificates come from the `cryptography` library.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets

from runtime.files import atomic_write
from runtime.keys import Keys
from runtime.secure import IDENTITY_VERSION

ROLES = ("env", "topology", "recorder", "observer")
VALID_DAYS = 30


def _write_secret(path: str, data: bytes) -> None:
    atomic_write(path, data, mode=0o600)


def identity_dir(directory: str, name: str) -> str:
    """Where identity ``name`` of a secure run's credentials lives."""
    return os.path.join(directory, "agents", name) if name.startswith("agent-") \
        else os.path.join(directory, name)


def _names(max_agents: int) -> list[str]:
    return [*ROLES, *(f"agent-{n}" for n in range(max_agents))]


class _Authority:
    """A per-run CA that signs one certificate per identity (ECDSA P-256)."""

    def __init__(self, run_id: str):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        self.x509, self.hashes, self.ec, self.NameOID = x509, hashes, ec, NameOID
        self.now = datetime.datetime.now(datetime.timezone.utc)
        self.key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"cmarl run {run_id} CA")])
        self.cert = (self._builder(name, self.key.public_key(), name)
                     .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                     .add_extension(x509.KeyUsage(
                         digital_signature=True, key_cert_sign=True, crl_sign=True,
                         content_commitment=False, key_encipherment=False,
                         data_encipherment=False, key_agreement=False, encipher_only=False,
                         decipher_only=False), critical=True)
                     .sign(self.key, hashes.SHA256()))

    def _builder(self, subject, public_key, issuer):
        x509 = self.x509
        return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer)
                .public_key(public_key).serial_number(x509.random_serial_number())
                .not_valid_before(self.now - datetime.timedelta(minutes=5))
                .not_valid_after(self.now + datetime.timedelta(days=VALID_DAYS)))

    def issue(self, common_name: str, hosts: list[str] = ()) -> tuple[bytes, bytes]:
        """(key PEM, certificate PEM) for ``common_name``; ``hosts`` become its subject
        alternative names (a server's: TLS checks the endpoint's host against them)."""
        from cryptography.hazmat.primitives import serialization
        from cryptography.x509.oid import ExtendedKeyUsageOID

        x509 = self.x509
        key = self.ec.generate_private_key(self.ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(self.NameOID.COMMON_NAME, common_name)])
        b = (self._builder(subject, key.public_key(), self.cert.subject)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.ExtendedKeyUsage(
                 [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                 critical=False))
        if hosts:
            alt = []
            for h in hosts:
                try:
                    alt.append(x509.IPAddress(ipaddress.ip_address(h)))
                except ValueError:
                    alt.append(x509.DNSName(h))
            b = b.add_extension(x509.SubjectAlternativeName(alt), critical=False)
        cert = b.sign(self.key, self.hashes.SHA256())
        key_pem = key.private_bytes(serialization.Encoding.PEM,
                                    serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption())
        return key_pem, cert.public_bytes(serialization.Encoding.PEM)

    def ca_pem(self) -> bytes:
        from cryptography.hazmat.primitives import serialization

        return self.cert.public_bytes(serialization.Encoding.PEM)


def acl(keys: Keys, max_agents: int) -> dict:
    """The router's access_control section: default deny, and per identity only what its role
    needs. Flows are seen from the router: ingress is what a session sends it, egress what it
    forwards to a session. A subscriber needs its declaration in and the samples out; a
    liveliness watcher needs its declaration and query in and the tokens out; a querier needs the
    query in and the reply out; a queryable the query out and the reply in."""
    p = keys.prefix
    rules: list[dict] = []
    policies: list[dict] = []

    def rule(rid, flows, messages, exprs):
        rules.append({"id": rid, "permission": "allow", "flows": flows, "messages": messages,
                      "key_exprs": exprs})
        return rid

    def subscribe(rid, exprs):
        return [rule(f"{rid}-sub", ["ingress"], ["declare_subscriber"], exprs),
                rule(f"{rid}-recv", ["egress"], ["put"], exprs)]

    def publish(rid, exprs):
        return [rule(f"{rid}-put", ["ingress"], ["put"], exprs)]

    def watch(rid, exprs):
        return [rule(f"{rid}-watch", ["ingress"],
                     ["declare_liveliness_subscriber", "liveliness_query"], exprs),
                rule(f"{rid}-tokens", ["egress"], ["liveliness_token"], exprs)]

    def token(rid, expr):
        return [rule(f"{rid}-token", ["ingress"], ["liveliness_token"], [expr])]

    def ask(rid, exprs):
        return [rule(f"{rid}-query", ["ingress"], ["query"], exprs),
                rule(f"{rid}-reply", ["egress"], ["reply"], exprs)]

    def answer(rid, exprs):
        return [rule(f"{rid}-queryable", ["ingress"], ["declare_queryable"], exprs),
                rule(f"{rid}-asked", ["egress"], ["query"], exprs),
                rule(f"{rid}-answer", ["ingress"], ["reply"], exprs)]

    # which subscribers and queryables exist is no secret: every session may learn of them
    # (a publisher waits for a matching subscriber before its first put)
    seen = [rule("declarations", ["egress"], ["declare_subscriber", "declare_queryable"],
                 [f"{p}/**"])]
    stop = subscribe("stop", [keys.stop])
    grants = {
        "env": [*subscribe("env", [keys.env_inbox]),
                *publish("env", [f"{p}/agent/*/obs", keys.tick, keys.event, keys.restart]),
                *watch("env", [keys.alive_agents, keys.alive_role("recorder"),
                               keys.alive_role("topology")]),
                *token("env", keys.alive_role("env"))],
        "topology": [*subscribe("topology", [keys.tick]),
                     *publish("topology", [f"{p}/agent/*/weights", keys.event,
                                           keys.restart]),
                     *watch("topology", [keys.alive_agents]),
                     *answer("topology", [keys.join, keys.config]),
                     *token("topology", keys.alive_role("topology"))],
        # the recorder lives in the launcher of `cmarl run`: the one identity that may stop a run
        "recorder": [*subscribe("recorder", [keys.metrics_inbox, keys.tick]),
                     *publish("recorder", [keys.stop]),
                     *watch("recorder", [f"{p}/alive/**"]),
                     *answer("recorder", [keys.status]),
                     *token("recorder", keys.alive_role("recorder"))],
        # an operator's view: the status and config queries, the rounds and membership events
        "observer": [*ask("observer", [keys.status, keys.config]),
                     *subscribe("observer", [keys.tick, keys.event, keys.restart])],
    }
    for n in range(max_agents):
        grants[f"agent-{n}"] = [
            *subscribe(f"agent-{n}", [keys.agent_inbox(n)]),
            *publish(f"agent-{n}", [keys.action(n), f"{p}/agent/*/gossip/{n}", keys.report(n)]),
            *watch(f"agent-{n}", [keys.alive_agents, keys.alive_role("env"),
                                  keys.alive_role("recorder")]),
            *token(f"agent-{n}", keys.alive_agent(n)),
            *ask(f"agent-{n}", [keys.join, keys.config]),
        ]
    subjects = []
    for name, granted in grants.items():
        # both proofs at once: the login and the certificate's common name must name it
        subjects.append({"id": name, "usernames": [name], "cert_common_names": [name]})
        policies.append({"id": name, "subjects": [name], "rules": [*seen, *stop, *granted]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_config(directory: str, keys: Keys, max_agents: int, listen: list[str]) -> dict:
    r = os.path.join(directory, "router")
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "transport": {
            "link": {"tls": {"root_ca_certificate": os.path.join(directory, "ca.pem"),
                             "listen_private_key": os.path.join(r, "key.pem"),
                             "listen_certificate": os.path.join(r, "cert.pem"),
                             "enable_mtls": True}},
            "auth": {"usrpwd": {"dictionary_file": os.path.join(r, "passwords")}},
        },
        "access_control": acl(keys, max_agents),
    }


def create(directory: str, run_id: str, max_agents: int, hosts: list[str] = (),
           listen: list[str] = ("tls/127.0.0.1:7447",), paths_as: str | None = None) -> str:
    """Write a run's credentials and the router's config into ``directory``; returns the path
    of the router's zenoh.json5. ``hosts``: extra names the router is reached by (127.0.0.1 and
    localhost are always in its certificate). ``paths_as``: where ``directory`` will be seen by
    the router (a container's mount point), for the paths inside zenoh.json5."""
    keys = Keys(run_id)
    if not 1 <= max_agents <= 1024:
        raise ValueError(f"max_agents must lie in [1, 1024], got {max_agents}")
    for h in hosts:  # before anything is written: a certificate names ASCII hosts only
        try:
            ipaddress.ip_address(h)
        except ValueError:
            if not re.fullmatch(r"[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?", h):
                raise ValueError(f"--host {h!r} is neither an IP address nor an ASCII host "
                                 f"name") from None
    os.makedirs(directory, mode=0o700, exist_ok=True)
    os.chmod(directory, 0o700)
    ca = _Authority(run_id)
    ca_pem = ca.ca_pem()
    atomic_write(os.path.join(directory, "ca.pem"), ca_pem)
    router = os.path.join(directory, "router")
    os.makedirs(router, mode=0o700, exist_ok=True)
    key, cert = ca.issue("router", ["127.0.0.1", "localhost", *hosts])
    _write_secret(os.path.join(router, "key.pem"), key)
    atomic_write(os.path.join(router, "cert.pem"), cert)
    lines = []
    os.makedirs(os.path.join(directory, "agents"), mode=0o700, exist_ok=True)
    for name in _names(max_agents):
        d = identity_dir(directory, name)
        os.makedirs(d, mode=0o700, exist_ok=True)
        password = secrets.token_urlsafe(24)
        agent = int(name.split("-", 1)[1]) if name.startswith("agent-") else None
        key, cert = ca.issue(name)
        _write_secret(os.path.join(d, "identity.json"), json.dumps(
            {"version": IDENTITY_VERSION, "name": name, "user": name, "password": password,
             "run": run_id, "agent": agent}, indent=1).encode())
        _write_secret(os.path.join(d, "key.pem"), key)
        atomic_write(os.path.join(d, "cert.pem"), cert)
        atomic_write(os.path.join(d, "ca.pem"), ca_pem)
        lines.append(f"{name}:{password}\n")
    _write_secret(os.path.join(router, "passwords"), "".join(lines).encode())
    conf = router_config(paths_as or os.path.abspath(directory), keys, max_agents, listen)
    path = os.path.join(router, "zenoh.json5")
    _write_secret(path, json.dumps(conf, indent=1).encode())
    return path
