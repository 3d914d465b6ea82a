"""Opening a Zenoh session: the one function every process uses (service, simulator, tools,
benchmarks, tests). Key expressions are in ``guidance.wire``; the bus on top is
``guidance.service.bus.ZenohBus``.

``ZenohConfig`` is the fleet config's ``zenoh`` section (``guidance.service.config``); the
simulator builds one from its ``sim.zenoh_connect`` / ``sim.zenoh_listen``. The session:

- connects to ``connect`` and listens on ``listen``, both explicit;
- with no ``listen`` endpoint, listens on loopback only, on a port the kernel picks
  (``tcp/127.0.0.1:0``). Zenoh 1.x's own default for a peer is ``tcp/[::]:0``, every
  interface. A peer needs *some* listener: peers do not relay for each other (nor does a
  router broker between them), each pair links directly, and a peer learns the others'
  listen locators by gossip. The loopback listener keeps that working between processes of
  one machine; a process that peers on other machines must reach names a reachable interface
  in ``listen`` (e.g. ``tcp/192.168.1.10:7447``);
- multicast scouting off (on only if the fleet config says ``multicast_scouting: true``);
- mode ``peer`` (``router``: the one fts-swarm runs in its own process).

Security profiles (``profile``; docs/security.md):

- ``insecure-loopback`` (the default): the above, plain tcp; a loud warning when it listens
  beyond loopback;
- ``fleet-tls``: mutual TLS. Every endpoint is ``tls/...``; a ``peer`` session becomes a Zenoh
  ``client`` of the fleet's router (all its traffic goes through the router, where the access
  control list from ``access_control`` is enforced) and listens nowhere; each process presents
  its own identity's certificate (``<keys_dir>/<identity>.crt``, made by ``fts-keys``) and
  checks the other side's against the fleet CA (``<keys_dir>/ca.crt``).

``config_file``: a user's Zenoh JSON5 file (``zenoh.Config.from_file``), so that every Zenoh
setting is reachable; the settings above are written over it (``session_config``, the one
place where a session's configuration is made).
"""

from __future__ import annotations

import ipaddress
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from .errors import GuidanceError
from .wire import (
    check_chunk,
    cmd_key,
    fleet_keys,
    goal_key,
    goal_wildcard,
    state_key,
    state_wildcard,
    status_key,
    status_wildcard,
)

log = logging.getLogger(__name__)

Mode = Literal["peer", "router", "client"]
Profile = Literal["insecure-loopback", "fleet-tls"]
PROFILES: tuple[str, ...] = ("insecure-loopback", "fleet-tls")
LOOPBACK_LISTEN = ("tcp/127.0.0.1:0",)  # the listener of a session given no listen endpoint
GCS_IDENTITY = "gcs"  # the ground-station tools' certificate common name
SIM_IDENTITY = "sim"  # the simulator's (obstacle states)
ROUTER_IDENTITY = "router"  # the fleet router's (its certificate also names its addresses)
RESERVED_IDENTITIES = (GCS_IDENTITY, SIM_IDENTITY, ROUTER_IDENTITY)
CA_CERT = "ca.crt"


def cert_file(keys_dir: str | Path, identity: str) -> Path:
    return Path(keys_dir) / f"{identity}.crt"


def key_file(keys_dir: str | Path, identity: str) -> Path:
    return Path(keys_dir) / f"{identity}.key"


class BusError(GuidanceError, ConnectionError):
    """A Zenoh session cannot be opened (bad endpoint, port taken); names the endpoints."""


@dataclass(frozen=True)
class ZenohConfig:
    """Zenoh endpoints (``tcp/127.0.0.1:7447``) and security; the fleet config's ``zenoh``
    section. ``identity`` is set by each program (a vehicle's id, ``gcs``, ``sim``,
    ``router``), not written in the fleet file."""

    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    profile: Profile = "insecure-loopback"
    config_file: str = ""  # a Zenoh JSON5 file merged under our settings ("": none)
    keys_dir: str = ""  # fleet-tls: the directory fts-keys wrote (ca.crt, <identity>.crt/.key)
    identity: str = ""


def endpoint_host(endpoint: str) -> str:
    """``tcp/127.0.0.1:7447`` -> ``127.0.0.1``; ``tls/[::1]:7447`` -> ``::1``."""
    addr = endpoint.partition("/")[2].partition("#")[0]
    host = addr.rpartition(":")[0] if ":" in addr else addr
    return host.strip("[]")


def is_loopback(endpoint: str) -> bool:
    host = endpoint_host(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def exposed(zc: ZenohConfig) -> list[str]:
    """The listen endpoints of an ``insecure-loopback`` session beyond loopback (warned about
    loudly at open); none for ``fleet-tls``."""
    if zc.profile != "insecure-loopback":
        return []
    return [ep for ep in (zc.listen or LOOPBACK_LISTEN) if not is_loopback(ep)]


def check_zenoh(zc: ZenohConfig, mode: Mode = "peer") -> Mode:
    """The rules of ``zc``'s profile (``BusError`` names key, value and rule); returns the
    session's effective mode (``fleet-tls``: a peer is the router's client)."""
    if zc.profile not in PROFILES:
        raise BusError(f"zenoh.profile: {zc.profile!r} must be one of {', '.join(PROFILES)}")
    if zc.config_file and not Path(zc.config_file).is_file():
        raise BusError(f"zenoh.config_file: {zc.config_file!r} is not a readable file")
    if zc.profile == "insecure-loopback":
        return mode
    for name, eps in (("connect", zc.connect), ("listen", zc.listen)):
        for ep in eps:
            if not ep.startswith("tls/"):
                raise BusError(
                    f"zenoh.{name}: {ep!r} is not a tls/ endpoint (profile fleet-tls opens no "
                    "plain tcp/udp link)"
                )
    if not zc.keys_dir:
        raise BusError("zenoh.keys_dir: empty; profile fleet-tls needs the fts-keys directory")
    if not zc.identity:
        raise BusError("zenoh identity: empty; profile fleet-tls needs this process's identity")
    for path in (
        Path(zc.keys_dir) / CA_CERT,
        cert_file(zc.keys_dir, zc.identity),
        key_file(zc.keys_dir, zc.identity),
    ):
        if not path.is_file():
            raise BusError(
                f"zenoh.keys_dir: {path} is missing (identity {zc.identity!r}; make it with "
                "fts-keys)"
            )
    if mode == "router":
        if not zc.listen:
            raise BusError("zenoh.listen: empty; the fleet-tls router needs a tls/ endpoint")
        return "router"
    if not zc.connect:
        raise BusError("zenoh.connect: empty; a fleet-tls session connects to the router")
    return "client"


def session_config(zc: ZenohConfig, mode: Mode = "peer", acl: dict[str, Any] | None = None) -> Any:
    """The ``zenoh.Config`` of a session (see the module docstring): the user's
    ``config_file`` (if any) with our settings written over it; ``acl``: an
    ``access_control`` section (the router's). Raises ``BusError`` / ``zenoh.ZError``."""
    import zenoh

    eff = check_zenoh(zc, mode)
    conf = zenoh.Config.from_file(zc.config_file) if zc.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(eff))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(zc.multicast_scouting)))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect)))
    if zc.profile == "insecure-loopback":
        conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen or LOOPBACK_LISTEN)))
    else:
        conf.insert_json5(
            "listen/endpoints", json.dumps(list(zc.listen) if eff == "router" else [])
        )
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
        crt = str(cert_file(zc.keys_dir, zc.identity).resolve())
        key = str(key_file(zc.keys_dir, zc.identity).resolve())
        tls = {
            "root_ca_certificate": str((Path(zc.keys_dir) / CA_CERT).resolve()),
            "listen_certificate": crt,
            "listen_private_key": key,
            "connect_certificate": crt,
            "connect_private_key": key,
            "enable_mtls": True,
            "verify_name_on_connect": True,
        }
        for name, value in tls.items():
            conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if acl is not None:
        conf.insert_json5("access_control", json.dumps(acl))
    return conf


def open_session(
    zc: ZenohConfig,
    mode: Mode = "peer",
    link_wait_s: float = 0.0,
    acl: dict[str, Any] | None = None,
) -> Any:
    """Open a ``zenoh.Session``; ``BusError`` names the endpoints when it cannot.

    ``link_wait_s`` > 0 with connect endpoints: wait (at most that long) until the session
    has a first link, so a first query does not go out into an empty network. Not reaching
    an endpoint is no error (Zenoh keeps trying): what then does not answer says so.
    Logs the active security profile; warns loudly when ``insecure-loopback`` listens beyond
    loopback.
    """
    import zenoh

    listen = list(zc.listen or LOOPBACK_LISTEN)
    eff = check_zenoh(zc, mode)
    try:
        session = zenoh.open(session_config(zc, mode, acl))
    except zenoh.ZError as exc:
        raise BusError(
            f"zenoh: cannot open a {mode} session (profile={zc.profile}, "
            f"connect={list(zc.connect)}, listen={listen}): {exc}"
        ) from None
    if zc.profile == "insecure-loopback":
        wide = exposed(zc)
        if wide:
            log.warning(
                "zenoh: INSECURE profile insecure-loopback listens beyond loopback on %s: any "
                "process that reaches it can command the fleet (use profile fleet-tls)",
                wide,
            )
        log.info("zenoh: security profile insecure-loopback (%s)", mode)
    else:
        log.info(
            "zenoh: security profile fleet-tls (mTLS, identity %r, %s%s)",
            zc.identity,
            eff,
            ", access control on" if acl else "",
        )
    if zc.connect and link_wait_s > 0.0:
        deadline = time.monotonic() + link_wait_s
        while time.monotonic() < deadline:
            if list(session.info.routers_zid()) or list(session.info.peers_zid()):
                break
            time.sleep(0.02)
    return session


# ---------------------------------------------------------------------------- access control

_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable"]


def access_control(fleet: str, vehicle_ids: Sequence[str]) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for a fleet-tls router (subjects: certificate
    common names, default deny):

    - vehicle ``v``: puts ``state/v`` and its goal announcement ``goal/v``; declares (and
      replies on) only its own ``goal/v``, ``status/v``, ``cmd/v`` queryables; subscribes to
      the fleet's states and goal announcements;
    - ``gcs``: queries ``goal/v``, ``cmd/v``, ``status/v`` of one named vehicle at a time
      (a wildcard goal/cmd query is included in no rule: denied) and the status wildcard;
      subscribes to anything of the fleet;
    - ``sim``: puts states except a vehicle's (obstacle states);
    - every fleet identity receives (egress) what the fleet's keys carry; nothing else.
    """
    check_chunk("fleet", fleet)
    for vid in vehicle_ids:
        check_chunk("id", vid)
        if vid in RESERVED_IDENTITIES:
            raise BusError(
                f"vehicles: id {vid!r} is reserved for an identity ({', '.join(RESERVED_IDENTITIES)})"
            )
    all_keys = fleet_keys(fleet)
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(
        rid: str,
        messages: list[str],
        keys: list[str],
        flow: str = "ingress",
        permission: str = "allow",
    ) -> str:
        rules.append(
            {
                "id": rid,
                "messages": messages,
                "flows": [flow],
                "permission": permission,
                "key_exprs": keys,
            }
        )
        return rid

    def subject(sid: str, cns: list[str]) -> str:
        subjects.append({"id": sid, "cert_common_names": cns})
        return sid

    everyone = [*vehicle_ids, GCS_IDENTITY, SIM_IDENTITY]
    policies.append(
        {
            "id": "fleet-egress",
            "subjects": [subject("fleet", everyone)],
            "rules": [rule("egress", _ALL_MESSAGES, [all_keys], "egress")],
        }
    )
    for vid in vehicle_ids:
        own = [goal_key(fleet, vid), status_key(fleet, vid), cmd_key(fleet, vid)]
        policies.append(
            {
                "id": f"vehicle-{vid}",
                "subjects": [subject(f"vehicle-{vid}", [vid])],
                "rules": [
                    rule(f"{vid}-put", ["put"], [state_key(fleet, vid), goal_key(fleet, vid)]),
                    rule(f"{vid}-serve", ["declare_queryable", "reply"], own),
                    rule(
                        f"{vid}-sub",
                        ["declare_subscriber"],
                        [state_wildcard(fleet), goal_wildcard(fleet)],
                    ),
                ],
            }
        )
    one_each = [
        k
        for vid in vehicle_ids
        for k in (goal_key(fleet, vid), cmd_key(fleet, vid), status_key(fleet, vid))
    ]
    policies.append(
        {
            "id": "gcs",
            "subjects": [subject("gcs", [GCS_IDENTITY])],
            "rules": [
                rule("gcs-query", ["query"], [*one_each, status_wildcard(fleet)]),
                rule("gcs-sub", ["declare_subscriber"], [all_keys]),
            ],
        }
    )
    sim_rules = [rule("sim-put", ["put"], [state_wildcard(fleet)])]
    if vehicle_ids:
        sim_rules.append(
            rule(
                "sim-not-vehicles",
                ["put"],
                [state_key(fleet, v) for v in vehicle_ids],
                permission="deny",
            )
        )
    policies.append({"id": "sim", "subjects": [subject("sim", [SIM_IDENTITY])], "rules": sim_rules})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }
