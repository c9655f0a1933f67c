"""A role's identity in a secure run: who it is to the router, and how its session proves it.

An identity is a directory made by ``cmarl secure init`` (or by ``cmarl run --secure``)::

    identity.json   {"version": 1, "name": "agent-3", "user": "agent-3", "password": "...",
                     "run": "<run id>", "agent": 3}           (mode 0600)
    key.pem         the identity's private key                (mode 0600)
    cert.pem        its certificate, common name = name, signed by the run's CA
    ca.pem          the run's CA certificate: the only one this session trusts

A session opened with an identity is a Zenoh *client* of the run's router over TLS, with mutual
TLS and a usrpwd login, so that every message it sends or receives crosses the router's access
control (peers would talk to each other directly and bypass it: zenoh issue #2137).
"""

from __future__ import annotations

import json
import os
import re
import stat
from dataclasses import dataclass

import zenoh

from .transport import TransportError

IDENTITY_VERSION = 1
_NAME = re.compile(r"(env|topology|recorder|observer|agent-(0|[1-9][0-9]{0,8}))", re.ASCII)
FILES = ("identity.json", "key.pem", "cert.pem", "ca.pem")


@dataclass(frozen=True)
class Identity:
    name: str  # "env", "topology", "recorder", "observer" or "agent-<n>"; the cert's CN
    user: str
    password: str
    run: str
    agent: int | None
    directory: str

    def path(self, name: str) -> str:
        return os.path.join(self.directory, name)

    def apply(self, conf: zenoh.Config) -> None:
        """Make ``conf`` a client session that logs in as this identity over mutual TLS."""
        try:
            conf.insert_json5("mode", '"client"')
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("transport/link/tls", json.dumps({
                "root_ca_certificate": self.path("ca.pem"),
                "enable_mtls": True,
                "connect_private_key": self.path("key.pem"),
                "connect_certificate": self.path("cert.pem"),
            }))
            conf.insert_json5("transport/auth/usrpwd", json.dumps(
                {"user": self.user, "password": self.password}))
        except Exception as exc:
            raise TransportError(f"invalid identity {self.directory}: {exc}") from None


def load_identity(directory: str) -> Identity:
    """Read and check an identity directory; TransportError with a one-line reason if it is
    not one (missing file, malformed identity.json, a key others can read)."""
    for name in FILES:
        p = os.path.join(directory, name)
        if not os.path.isfile(p):
            raise TransportError(f"{directory} is not a cmarl identity: {name} is missing")
    for name in ("identity.json", "key.pem"):
        p = os.path.join(directory, name)
        if os.stat(p).st_mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise TransportError(f"{p} is readable by others: it holds a secret (chmod 600 it)")
    try:
        with open(os.path.join(directory, "identity.json"), "rb") as fh:
            doc = json.loads(fh.read(65536))
    except (OSError, ValueError) as exc:
        raise TransportError(f"{directory}/identity.json cannot be read: {exc}") from None
    if not isinstance(doc, dict) or doc.get("version") != IDENTITY_VERSION:
        raise TransportError(f"{directory}/identity.json is not a version {IDENTITY_VERSION} "
                             f"cmarl identity")
    name, user, password, run = (doc.get(k) for k in ("name", "user", "password", "run"))
    if not (isinstance(name, str) and _NAME.fullmatch(name)):
        raise TransportError(f"{directory}/identity.json: bad name {name!r}")
    if not all(isinstance(v, str) and v and ":" not in v and "\n" not in v
               for v in (user, password)) or not isinstance(run, str):
        raise TransportError(f"{directory}/identity.json: user, password and run must be "
                             f"non-empty strings without ':' or newlines")
    agent = int(name.split("-", 1)[1]) if name.startswith("agent-") else None
    if doc.get("agent") != agent:
        raise TransportError(f"{directory}/identity.json: agent {doc.get('agent')!r} does not "
                             f"match the name {name!r}")
    return Identity(name, user, password, run, agent, os.path.abspath(directory))
