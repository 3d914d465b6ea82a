"""The fleet-tls profile (guidance.zenoh_session, tools/keys.py): real certificates made by
fts-keys, a real router session with the generated access control list, real mTLS clients on
loopback (multicast scouting off, free ports)."""

from __future__ import annotations

import json
import stat
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from cryptography import x509
from cryptography.x509.oid import NameOID

from guidance.ports import free_port
from guidance.service.bus import ZenohBus
from guidance.wire import (
    KIND_OBSTACLE,
    KIND_VEHICLE,
    NeighbourState,
    cmd_key,
    goal_key,
    goal_wildcard,
    state_key,
    state_wildcard,
    status_key,
)
from guidance.zenoh_session import (
    BusError,
    ZenohConfig,
    access_control,
    cert_file,
    key_file,
    open_session,
    session_config,
)
from tests.helpers import wait_for
from tools.keys import main as keys_main
from tools.keys import make_keys

FLEET = "F"
IDS = ("a0", "a1")
LINK_S = 5.0


def _state(vid: str, seq: int, kind: int = KIND_VEHICLE) -> bytes:
    return NeighbourState(vid, kind, seq, 1.0, 1.0, 2.0, -5.0, 0.0, 0.0).encode()


@pytest.fixture(scope="module")
def keys(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("keys") / "fleet"
    make_keys(FLEET, IDS, out)
    return out


@pytest.fixture(scope="module")
def router(keys: Path) -> Iterator[str]:
    ep = f"tls/127.0.0.1:{free_port()}"
    zc = ZenohConfig(listen=(ep,), profile="fleet-tls", keys_dir=str(keys), identity="router")
    session = open_session(zc, mode="router", acl=access_control(FLEET, IDS))
    try:
        yield ep
    finally:
        session.close()


def tls(router: str, keys: Path, identity: str) -> ZenohConfig:
    return ZenohConfig(
        connect=(router,), profile="fleet-tls", keys_dir=str(keys), identity=identity
    )


def linked(session: Any) -> bool:
    return bool(list(session.info.routers_zid()))


@pytest.fixture
def bus_of(router: str, keys: Path) -> Iterator[Any]:
    opened: list[ZenohBus] = []

    def make(identity: str) -> ZenohBus:
        bus = ZenohBus(tls(router, keys, identity), link_wait_s=LINK_S)
        opened.append(bus)
        return bus

    try:
        yield make
    finally:
        for b in opened:
            b.close()


# ------------------------------------------------------------------------------- fts-keys


def test_keys_are_0600_and_named_by_identity(keys: Path) -> None:
    ca = x509.load_pem_x509_certificate((keys / "ca.crt").read_bytes())
    for ident in (*IDS, "gcs", "sim", "router"):
        mode = stat.S_IMODE(key_file(keys, ident).stat().st_mode)
        assert mode == 0o600, f"{ident}.key mode {oct(mode)}"
        cert = x509.load_pem_x509_certificate(cert_file(keys, ident).read_bytes())
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == ident
        cert.verify_directly_issued_by(ca)
    assert stat.S_IMODE((keys / "ca.key").stat().st_mode) == 0o600


def test_keys_cli_never_prints_a_key_and_refuses_to_overwrite(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    assert keys_main(["--config", str(cfg), "--out", str(tmp_path / "k")]) == 0
    out = capsys.readouterr()
    assert "PRIVATE KEY" not in out.out + out.err
    assert keys_main(["--config", str(cfg), "--out", str(tmp_path / "k")]) != 0
    assert "exists" in capsys.readouterr().err
    before = cert_file(tmp_path / "k", "gcs").read_bytes()
    assert keys_main(["--config", str(cfg), "--out", str(tmp_path / "k"), "--only", "gcs"]) == 0
    assert cert_file(tmp_path / "k", "gcs").read_bytes() != before  # rotated, same CA


# ------------------------------------------------------------------------- profile rules


def test_fleet_tls_refuses_plain_endpoints_and_missing_keys(keys: Path) -> None:
    with pytest.raises(BusError, match="not a tls/ endpoint"):
        session_config(
            ZenohConfig(
                connect=("tcp/127.0.0.1:7447",),
                profile="fleet-tls",
                keys_dir=str(keys),
                identity="a0",
            )
        )
    with pytest.raises(BusError, match=r"nobody\.crt is missing"):
        session_config(
            ZenohConfig(
                connect=("tls/127.0.0.1:7447",),
                profile="fleet-tls",
                keys_dir=str(keys),
                identity="nobody",
            )
        )


def test_user_zenoh_file_is_merged_under_our_settings(tmp_path: Path, keys: Path) -> None:
    f = tmp_path / "zenoh.json5"
    f.write_text(
        '{ mode: "router", scouting: { multicast: { enabled: true } },\n'
        "  // a setting we do not make: kept\n"
        "  queries_default_timeout: 4321 }\n"
    )
    conf = session_config(ZenohConfig(connect=("tcp/127.0.0.1:7447",), config_file=str(f)))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("queries_default_timeout")) == 4321
    conf = session_config(tls("tls/127.0.0.1:7447", keys, "a0"))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    with pytest.raises(BusError, match="config_file"):
        session_config(ZenohConfig(config_file=str(tmp_path / "missing.json5")))


# ---------------------------------------------------------------------- mTLS and the ACL


def test_no_certificate_no_link(router: str, keys: Path, tmp_path: Path) -> None:
    """A client that trusts the CA but has no certificate, and one with a certificate of
    another CA, never get a link to the router (the router asks for a client certificate)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(keys / "ca.crt")))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)  # a client that reaches no router does not open
    other = tmp_path / "other"
    make_keys(FLEET, IDS, other)
    forged = ZenohConfig(
        connect=(router,), profile="fleet-tls", keys_dir=str(other), identity="gcs"
    )
    with pytest.raises(BusError):
        open_session(forged)


def test_vehicle_cannot_speak_for_another(bus_of: Any) -> None:
    gcs, a1 = bus_of("gcs"), bus_of("a1")
    got: list[str] = []
    lock = threading.Lock()

    def on_state(key: str, payload: bytes) -> None:
        with lock:
            got.append(key)

    gcs.subscribe(state_wildcard(FLEET), on_state)

    def own_arrived() -> bool:
        a1.publish(state_key(FLEET, "a0"), _state("a0", 1))  # forged: denied by the router
        a1.publish(state_key(FLEET, "a1"), _state("a1", 1))  # its own: allowed
        with lock:
            return state_key(FLEET, "a1") in got

    wait_for(own_arrived, LINK_S, "a1's own state at the ground station", every_s=0.05)
    with lock:
        assert state_key(FLEET, "a0") not in got  # sent before each own state, never delivered


def test_only_the_ground_station_commands(bus_of: Any) -> None:
    a0, a1, gcs = bus_of("a0"), bus_of("a1"), bus_of("gcs")
    asked: list[tuple[str, bytes]] = []
    for key in (goal_key(FLEET, "a0"), cmd_key(FLEET, "a0"), status_key(FLEET, "a0")):
        a0.serve(key, lambda k, p: (asked.append((k, p)), b'{"ok": true}')[1])
    wait_for(
        lambda: gcs.query(status_key(FLEET, "a0"), b"", 1.0),
        LINK_S,
        "a0's status at the ground station",
    )
    asked.clear()
    for key in (goal_key(FLEET, "a0"), cmd_key(FLEET, "a0")):
        assert a1.query(key, b'{"cmd": "hold"}', 0.5) == [], key
    assert gcs.query(goal_wildcard(FLEET), b'{"north_m": 0, "east_m": 0}', 0.5) == []
    assert asked == []  # neither a1's queries nor the wildcard reached the vehicle
    assert gcs.query(cmd_key(FLEET, "a0"), b'{"cmd": "hold"}', 2.0) == [b'{"ok": true}']
    assert asked == [(cmd_key(FLEET, "a0"), b'{"cmd": "hold"}')]


def test_a_vehicle_cannot_serve_another_and_sim_puts_only_obstacles(bus_of: Any) -> None:
    a1, gcs, sim = bus_of("a1"), bus_of("gcs"), bus_of("sim")
    a1.serve(cmd_key(FLEET, "a0"), lambda k, p: b'{"ok": "impostor"}')
    got: list[str] = []
    lock = threading.Lock()

    def on_state(key: str, payload: bytes) -> None:
        with lock:
            got.append(key)

    gcs.subscribe(state_wildcard(FLEET), on_state)

    def obstacle_arrived() -> bool:
        sim.publish(state_key(FLEET, "a0"), _state("a0", 1))  # a vehicle's: denied
        sim.publish(state_key(FLEET, "o1"), _state("o1", 1, KIND_OBSTACLE))
        with lock:
            return state_key(FLEET, "o1") in got

    wait_for(obstacle_arrived, LINK_S, "the obstacle state at the ground station", every_s=0.05)
    with lock:
        assert state_key(FLEET, "a0") not in got
    assert gcs.query(cmd_key(FLEET, "a0"), b'{"cmd": "hold"}', 0.5) == []  # no impostor reply


# ------------------------------------------------------------------------------- the CLIs


def test_router_cli_and_ground_station_tools_over_fleet_tls(tmp_path: Path) -> None:
    """fts-keys + fts-router (a subprocess) + a vehicle + the tools' FleetView (identity gcs):
    the fleet config alone carries the profile to every program."""
    import subprocess
    import sys

    from tools.common import FleetView, fleet_status, load_config, open_bus

    ep = f"tls/127.0.0.1:{free_port()}"
    src = (Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml").read_text()
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(
        src.replace("profile: insecure-loopback", "profile: fleet-tls")
        .replace('keys_dir: ""', f"keys_dir: {tmp_path / 'keys'}")
        .replace("connect: []", f"connect: [{ep}]")
    )
    assert keys_main(["--config", str(cfg_path), "--out", str(tmp_path / "keys")]) == 0
    cfg = load_config(cfg_path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.router", "--config", str(cfg_path), "--listen", ep],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "fleet-tls" in line, line
        zc = cfg.zenoh
        vehicle = ZenohBus(
            ZenohConfig(zc.connect, (), False, zc.profile, "", zc.keys_dir, "v0"), link_wait_s=5.0
        )
        try:
            vehicle.serve(status_key("demo", "v0"), lambda k, p: b'{"id": "v0"}')
            gcs = open_bus(FleetView(cfg, cfg.zenoh.connect).zenoh)
            try:
                got = wait_for(
                    lambda: fleet_status(gcs, "demo", 1.0), 10.0, "v0's status at the tools"
                )
                assert set(got) == {"v0"}
            finally:
                gcs.close()
        finally:
            vehicle.close()
    finally:
        proc.terminate()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


# -------------------------------------------------------------- identity binding (service)


def test_a_state_speaks_only_for_its_key() -> None:
    from guidance.service.neighbours import NeighbourTable, StaleRule

    t = NeighbourTable("me", 101.5, StaleRule())
    t.offer(_state("a0", 1), 1.0, key_id="a1")  # a0's payload on a1's key: dropped, counted
    t.offer(_state("a1", 1), 1.0, key_id="a1")
    assert t.snapshot((0.0, 0.0), 1.0).ids == ("a1",)
    assert t.counters["id_mismatch"] == 1


def test_wildcard_goal_and_command_requests_are_refused() -> None:
    from guidance.law import make_law
    from guidance.params import LawParams
    from guidance.service.config import load_service_config
    from guidance.service.service import Service
    from guidance.testing.fakelink import FakeLink
    from guidance.testing.memorybus import MemoryBus, MemoryHub

    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    cfg, _ = load_service_config(example, ["records.dir=''"])
    law = make_law(LawParams(w_av=(0.0, 0.0), delta_w=0.5))
    svc = Service(cfg, "v0", FakeLink(), MemoryBus(MemoryHub()), law=law)
    for key, payload in (
        ("fts/demo/cmd/*", b'{"cmd": "hold"}'),
        ("fts/demo/goal/**", b'{"north_m": 1, "east_m": 1}'),
    ):
        handler = svc._serve_cmd if "/cmd/" in key else svc._serve_goal
        reply = json.loads(handler(key, payload))
        assert reply["accepted"] is False and "does not name this vehicle" in reply["reason"]
    assert svc.status()["counters"]["wildcard_request_refused"] == 2
    assert svc.goals.goal_m == (250.0, 0.0)  # unchanged
    assert json.loads(svc._serve_cmd(cmd_key("demo", "v0"), b'{"cmd": "hold"}'))["accepted"]
    svc.goals.on_announcement("fts/demo/goal/*", b'{"north_m": 1, "east_m": 1}')
    assert "*" not in svc.goals.other_goals


def test_router_prints_a_zenohd_config_with_the_acl(
    keys: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.router import main as router_main

    src = (Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml").read_text()
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(
        src.replace("profile: insecure-loopback", "profile: fleet-tls").replace(
            'keys_dir: ""', f"keys_dir: {keys}"
        )
    )
    # keys were made for F/a0,a1: the router's files are what matter here
    argv = ["--config", str(cfg_path), "--listen", "tls/0.0.0.0:7447", "--print-config"]
    assert router_main(argv) == 0
    conf = json.loads(capsys.readouterr().out)
    assert conf["mode"] == "router" and conf["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert {"vehicle-v0", "gcs", "sim"} <= {p["id"] for p in acl["policies"]}


def _fleet_tls_data(**zenoh: Any) -> dict[str, Any]:
    import yaml

    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    data: dict[str, Any] = yaml.safe_load(example.read_text())
    data["zenoh"].update(profile="fleet-tls", keys_dir="keys", connect=["tls/h:7447"])
    data["zenoh"].update(zenoh)
    return data


@pytest.mark.parametrize(
    ("data", "key", "rule"),
    [
        (_fleet_tls_data(connect=["tcp/127.0.0.1:7447"]), "zenoh.connect[0]", "tls/ endpoints"),
        (_fleet_tls_data(listen=["udp/0.0.0.0:7447"]), "zenoh.listen[0]", "tls/ endpoints"),
        (_fleet_tls_data(keys_dir=""), "zenoh.keys_dir", "fts-keys"),
        ("gcs-vehicle", "vehicles[0].id", "reserved"),
    ],
)
def test_fleet_tls_config_rules_name_the_key(data: Any, key: str, rule: str) -> None:
    from guidance.config import build
    from guidance.errors import ConfigError
    from guidance.service.config import ServiceConfig, validate_service

    if data == "gcs-vehicle":
        data = _fleet_tls_data()
        data["vehicles"][0]["id"] = "gcs"
    with pytest.raises(ConfigError, match=rule) as exc:
        validate_service(build(ServiceConfig, data, "", {}), {})
    assert exc.value.key == key
    validate_service(build(ServiceConfig, _fleet_tls_data(), "", {}), {})  # the valid one


def test_insecure_beyond_loopback_is_flagged_and_the_profile_logged(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from guidance.zenoh_session import exposed

    assert exposed(ZenohConfig()) == []
    assert exposed(ZenohConfig(listen=("tcp/127.0.0.1:7447", "tcp/[::1]:7447"))) == []
    wide = ("tcp/0.0.0.0:7447", "tcp/192.168.1.10:7447", "udp/[::]:7447")
    assert exposed(ZenohConfig(listen=wide)) == list(wide)
    tls = ZenohConfig(listen=("tls/0.0.0.0:7447",), profile="fleet-tls")
    assert exposed(tls) == []
    with caplog.at_level("INFO", logger="guidance.zenoh_session"):
        open_session(ZenohConfig()).close()
    assert "security profile insecure-loopback" in caplog.text
    assert "INSECURE" not in caplog.text


# ---------------------------------------------------------------- requests: strict schema


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"north_m": true, "east_m": 0}', "must be a number"),
        (b'{"north_m": "5", "east_m": 0}', "must be a number"),
        (b'{"north_m": 1, "east_m": 0, "cmd": "hold"}', "unknown ['cmd']"),
        (b'{"north_m": 1e999999, "east_m": 0}', "not finite"),
        (b'{"north_m": ' + b"1" * 5000 + b', "east_m": 0}', "at most 4096"),
    ],
)
def test_goal_requests_are_typed_and_capped(payload: bytes, reason: str) -> None:
    from guidance.service import api
    from guidance.service.config import load_service_config

    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    cfg, _ = load_service_config(example, ["records.dir=''"])
    goals = api.Goals(cfg, "v0")
    reply, changed = goals.request(payload)
    assert not reply.accepted and not changed and reason in reply.reason, reply.reason
    assert goals.goal_m == (250.0, 0.0)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"cmd": true}', "must be a string"),
        (b'{"cmd": "hold", "vehicle": "*"}', "unknown ['vehicle']"),
        (b'{"cmd": "' + b"h" * 5000 + b'"}', "at most 4096"),
    ],
)
def test_command_requests_are_typed_and_capped(payload: bytes, reason: str) -> None:
    from guidance.service import api

    reply, cmd = api.command_request(payload)
    assert not reply.accepted and cmd is None and reason in reply.reason, reply.reason


def test_requests_beyond_the_rate_cap_are_refused_with_reason() -> None:
    from guidance.law import make_law
    from guidance.params import LawParams
    from guidance.service import api
    from guidance.service.config import load_service_config
    from guidance.service.service import Service
    from guidance.testing.fakelink import FakeLink
    from guidance.testing.memorybus import MemoryBus, MemoryHub

    cap = api.RateCap(rate_hz=2.0, burst=3)
    assert [cap.allow(0.0) for _ in range(4)] == [True, True, True, False]
    assert cap.allow(0.5) and not cap.allow(0.5)  # 2/s: one more after 0.5 s
    now = [100.0]
    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    cfg, _ = load_service_config(example, ["records.dir=''"])
    law = make_law(LawParams(w_av=(0.0, 0.0), delta_w=0.5))
    svc = Service(cfg, "v0", FakeLink(), MemoryBus(MemoryHub()), law=law, clock=lambda: now[0])
    key = cmd_key("demo", "v0")
    answers = [json.loads(svc._serve_cmd(key, b'{"cmd": "reset_stats"}')) for _ in range(25)]
    assert [a["accepted"] for a in answers] == [True] * api.REQUEST_BURST + [False] * 5
    assert "requests/s" in answers[-1]["reason"]
    assert svc.status()["counters"]["request_rate_refused"] == 5
    now[0] += 1.0  # ten more tokens
    assert json.loads(svc._serve_cmd(key, b'{"cmd": "reset_stats"}'))["accepted"]


# ----------------------------------------------------- router-side denial counters (fts-router)


def test_router_counts_denials_per_identity(tmp_path: Path) -> None:
    """fts-router --count-denials (a subprocess with the generated ACL): vehicle a1 putting a0's
    state and querying a0's goal is denied at the router and counted under a1's certificate
    name, in its log and in --denials-file; a1's own state is not counted."""
    import json
    import subprocess
    import sys

    keys = tmp_path / "keys"
    make_keys(FLEET, IDS, keys)
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(
        yaml.safe_dump({
            "schema_version": 1,
            "fleet": {"name": FLEET, "origin": {"lat_deg": 47.4, "lon_deg": 8.5}},
            "vehicles": [{"id": v, "altitude_m": 5.0, "goal_m": [0.0, 40.0 * i]}
                         for i, v in enumerate(IDS)],
            "zenoh": {"profile": "fleet-tls", "keys_dir": str(keys), "connect": [ep]},
        })
    )  # fmt: skip
    counts = tmp_path / "denials.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "tools.router", "--config", str(cfg_path), "--listen", ep,
         "--count-denials", "--denials-file", str(counts)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = next((ln for ln in proc.stdout if "listening" in ln), "")
        assert "fleet-tls" in line, line
        # the victim exists (as in a fleet): its goal queryable and its state subscription,
        # so a1's query and put have somewhere to go (a Zenoh client sends neither otherwise)
        a0 = ZenohBus(tls(ep, keys, "a0"), link_wait_s=LINK_S)
        a0.serve(goal_key(FLEET, "a0"), lambda k, p: b'{"accepted": false}')
        a0.subscribe(state_wildcard(FLEET), lambda k, p: None)
        a1 = ZenohBus(tls(ep, keys, "a1"), link_wait_s=LINK_S)
        try:
            a1.publish(state_key(FLEET, "a1"), _state("a1", 1))  # its own: allowed

            def counted() -> dict[str, Any] | None:
                a1.publish(state_key(FLEET, "a1"), _state("a1", 1))  # traffic: lines flow
                a1.publish(state_key(FLEET, "a0"), _state("a0", 1))
                a1.query(goal_key(FLEET, "a0"), b'{"north_m": 0, "east_m": 0}', 0.2)
                d = json.loads(counts.read_text()) if counts.is_file() else {}
                got = d.get("denied", {}).get("a1", {})
                goal = goal_key(FLEET, "a0")  # the query: decided from the cache, or refused
                ok = (got.get(f"Put {state_key(FLEET, 'a0')}", 0) >= 2
                      and got.get(f"Query {goal}", 0) + got.get(f"refused {goal}", 0) >= 1)  # fmt: skip
                return d if ok else None

            try:
                d = wait_for(counted, 30.0, "a1's denials counted at the router", every_s=0.3)
            except AssertionError as exc:
                raise AssertionError(f"{exc}: {counts.read_text()}") from None
            assert not any(k.endswith("fts/F/state/a1") for k in d["denied"]["a1"]), d
        finally:
            a1.close()
            a0.close()
    finally:
        proc.terminate()
        try:
            out = proc.communicate(timeout=10.0)[0]
        except subprocess.TimeoutExpired:
            proc.kill()
            out = proc.communicate()[0]
    assert "ACL denials so far" in out, out[-2000:]


def test_denial_counter_counts_decisions_and_refused_keys() -> None:
    """Lines in the words of Zenoh 1.10's access-control trace (as the router printed them for
    a1 querying a0's goal, then putting a0's state, then its own)."""
    from tools.router import DenialCounter

    zid = "90a98ed48331e62bf5b033eb25d040b3"
    who = f"{zid} on Interface(lo)+CertCommonName(a1)+Transport(Tls)+{zid}"
    kinds = ("Query", "Reply", "Put", "Delete", "Declare/Undeclare Queryable")
    lines = [
        "ACL (ingress): caching permissions for `fts/F/goal/a0` ...",
        *(f"{who} is unauthorized to {k} (ingress) on fts/F/goal/a0" for k in kinds),
        "ACL (egress): caching permissions for `fts/F/goal/a0` ...",
        f"{who} is unauthorized to Liveliness Query (egress) on fts/F/goal/a0",
        "ACL (ingress): caching permissions for `fts/F/state/a0` ...",
        *(f"{who} is unauthorized to {k} (ingress) on fts/F/state/a0" for k in kinds),
        f"Using cached result: {zid} is unauthorized to Put (ingress) on fts/F/state/a0",
        f"Using cached result: {zid} is unauthorized to Put (egress) on fts/F/state/a0",
        "ACL (ingress): caching permissions for `fts/F/state/a1` ...",
        f"{who} is unauthorized to Query (ingress) on fts/F/state/a1",
        f"{who} is authorized to Put (ingress) on fts/F/state/a1",
        f"Using cached result: {zid} is authorized to Put (ingress) on fts/F/state/a1",
    ]
    c = DenialCounter()
    for ln in lines:
        c.feed(ln)
    c.flush()
    assert c.snapshot() == {"a1": {"refused fts/F/goal/a0": 1, "refused fts/F/state/a0": 1,
                                   "Put fts/F/state/a0": 1}}  # fmt: skip
    assert c.total == 3


def test_the_rate_cap_is_per_requester_with_a_cap_on_all() -> None:
    """A flooding requester is refused, with the reason, while another requester is still
    answered; fresh ids (claims are cheap) are bounded by the cap on all requesters."""
    from guidance.service import api
    from guidance.service.config import load_service_config
    from guidance.service.service import Service
    from guidance.testing.fakelink import FakeLink
    from guidance.testing.memorybus import MemoryBus, MemoryHub

    now = [50.0]
    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    cfg, _ = load_service_config(example, ["records.dir=''"])
    hub = MemoryHub()
    svc = Service(cfg, "v0", FakeLink(), MemoryBus(hub), clock=lambda: now[0])
    key = cmd_key("demo", "v0")
    ask = b'{"cmd": "reset_stats"}'
    flood = [json.loads(svc._serve_cmd(key, ask, "rogue")) for _ in range(api.REQUEST_BURST + 5)]
    assert [a["accepted"] for a in flood].count(False) == 5
    assert "from this requester" in flood[-1]["reason"]
    assert json.loads(svc._serve_cmd(key, ask, "gcs-zid"))["accepted"]  # its own bucket
    # fresh ids every time: the cap on all requesters holds
    total = api.REQUEST_BURST * api.ALL_REQUESTERS
    fresh = [json.loads(svc._serve_cmd(key, ask, f"id{i}"))["accepted"] for i in range(total)]
    assert fresh.count(False) >= api.REQUEST_BURST
    refused = json.loads(svc._serve_cmd(key, ask, "another"))
    assert not refused["accepted"] and "from all requesters" in refused["reason"]
    assert len(svc._request_caps.each) <= api.MAX_REQUESTERS


def test_zenoh_queries_name_their_session_to_the_service() -> None:
    """ZenohBus.query attaches source_info: the serving side sees the asking session's id."""
    port = free_port()
    server = ZenohBus(ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",)))
    client = ZenohBus(ZenohConfig(connect=(f"tcp/127.0.0.1:{port}",)), link_wait_s=LINK_S)
    try:
        seen: list[str] = []

        def answer(key: str, payload: bytes, who: str) -> bytes:
            seen.append(who)
            return b"ok"

        server.serve_requests("t/req", answer)
        got = wait_for(lambda: client.query("t/req", b"x", 1.0), 10.0, "a reply")
        assert got == [b"ok"]
        assert seen and len(seen[0]) >= 16 and seen[0] == str(client._session.info.zid())
    finally:
        client.close()
        server.close()


def test_after_an_override_only_engage_re_engages_and_is_marked_unauthenticated() -> None:
    """The pilot took the vehicle: goals, brake, release, hold do not give it back; ``engage``
    does, and under insecure-loopback the service says (log) and counts that the requester is
    not authenticated (docs/security.md, "Re-engage after an override")."""
    from guidance.service.config import load_service_config
    from guidance.service.service import Service, State
    from guidance.testing.fakelink import FakeLink
    from guidance.testing.memorybus import MemoryBus, MemoryHub

    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    cfg, _ = load_service_config(example, ["records.dir=''"])
    svc = Service(cfg, "v0", FakeLink(), MemoryBus(MemoryHub()))
    svc.session.state = State.OVERRIDDEN
    key = cmd_key("demo", "v0")
    for cmd in ("release", "brake", "hold"):
        if cmd != "hold":  # (hold would hand the vehicle to the hold mode: a link action)
            svc._handle(cmd)
        assert svc.session.state is State.OVERRIDDEN
        assert json.loads(svc._serve_cmd(key, json.dumps({"cmd": cmd}).encode(), "x"))["accepted"]
    assert json.loads(svc._serve_goal(goal_key("demo", "v0"), b'{"north_m": 1, "east_m": 2}'))
    assert svc.session.state is State.OVERRIDDEN and "reengage_unauthenticated" not in svc.counters
    assert json.loads(svc._serve_cmd(key, b'{"cmd": "engage"}', "zid-of-someone"))["accepted"]
    assert svc.counters["reengage_unauthenticated"] == 1
