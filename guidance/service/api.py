"""The service's request/status API, pure: parse a request, decide, return the reply and the action.

No sockets, threads or clocks: ``service.Service`` serves these on the bus (``fts/<fleet>/goal/<id>``,
``cmd/<id>``, ``status/<id>``) and carries out the action they return; a test calls them directly.

- ``Goals``: this vehicle's goal and the other vehicles' (from the config and their
  announcements), the goal rules (finite, geofence, Assumption 3) and the goal request.
- ``command_request``: ``{"cmd": ...}`` -> the reply and the command to carry out.
- ``status_document``: the status JSON object from the service's parts.
"""

from __future__ import annotations

import json
import logging
import math
from collections import Counter
from dataclasses import dataclass
from typing import Any

from .config import ServiceConfig
from .controller import TickResult
from .goals import check_goal
from .neighbours import Snapshot

log = logging.getLogger(__name__)

COMMANDS = ("engage", "hold", "arm_takeoff", "brake", "release", "reset_stats")
IMMEDIATE = ("reset_stats",)  # no vehicle effect: done at once, in the bus thread
MAX_REQUEST_BYTES = 4096  # a goal or command request is a few dozen bytes; checked before parsing


REQUEST_RATE_HZ = 10.0  # goal + command requests a service answers per requester per second
REQUEST_BURST = 20  # ... and in a burst
ALL_REQUESTERS = 4  # every requester together: this many times the per-requester cap
MAX_REQUESTERS = 64  # requesters with a bucket of their own (the least recent goes beyond)


class RateCap:
    """Token bucket: ``allow(now_s)`` is False beyond ``rate_hz`` sustained / ``burst`` at once."""

    def __init__(self, rate_hz: float = REQUEST_RATE_HZ, burst: int = REQUEST_BURST) -> None:
        self.rate_hz, self.burst = rate_hz, float(burst)
        self._tokens: float = float(burst)
        self._last_s: float | None = None

    def allow(self, now_s: float) -> bool:
        if self._last_s is not None:
            self._tokens = min(self.burst, self._tokens + (now_s - self._last_s) * self.rate_hz)
        self._last_s = now_s
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


class RequestCaps:
    """The rate cap on goal and command requests, per requester and for all of them.

    A requester is the Zenoh session that asked (``source_info``'s session id, which our tools
    attach; "" when none is attached: all such requesters share one bucket). The id is the
    sender's claim, not an authenticated name (under ``fleet-tls`` the router checks who may ask
    at all: only ``gcs``); so a flood under fresh ids is bounded by the cap on all requesters
    together, and a flooding requester cannot use up another requester's bucket.
    ``check(requester, now_s)``: None (go on) or the refusal's reason."""

    def __init__(self, rate_hz: float = REQUEST_RATE_HZ, burst: int = REQUEST_BURST) -> None:
        self.rate_hz, self.burst = rate_hz, burst
        self.total = RateCap(rate_hz * ALL_REQUESTERS, burst * ALL_REQUESTERS)
        self.each: dict[str, RateCap] = {}

    def check(self, requester: str, now_s: float) -> str | None:
        cap = self.each.pop(requester, None)
        if cap is None:
            cap = RateCap(self.rate_hz, self.burst)
            if len(self.each) >= MAX_REQUESTERS:
                self.each.pop(next(iter(self.each)))  # the least recently heard
        self.each[requester] = cap  # most recent last
        if not cap.allow(now_s):
            return (f"refused: more than {self.rate_hz:g} requests/s from this requester "
                    f"(burst {self.burst}); try again later")  # fmt: skip
        if not self.total.allow(now_s):
            return (f"refused: more than {self.rate_hz * ALL_REQUESTERS:g} requests/s from all "
                    "requesters; try again later")  # fmt: skip
        return None


def _json_object(payload: bytes, keys: tuple[str, ...]) -> dict[str, Any]:
    """A request: at most ``MAX_REQUEST_BYTES`` (checked before any parse), a JSON object with
    exactly ``keys``. Raises ValueError / TypeError naming the rule."""
    if len(payload) > MAX_REQUEST_BYTES:
        raise ValueError(f"{len(payload)} bytes, at most {MAX_REQUEST_BYTES}")
    req = json.loads(payload)
    if not isinstance(req, dict):
        raise TypeError("request must be a JSON object")
    missing = [k for k in keys if k not in req]
    extra = sorted(set(req) - set(keys))
    if missing or extra:
        raise KeyError(f"missing {missing}, unknown {extra}" if extra else f"missing {missing}")
    return req


def _number(req: dict[str, Any], key: str) -> float:
    """A JSON number (``true`` and ``"5"`` are not); NaN / inf pass here, the goal rules refuse them."""
    v = req[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"{key} must be a number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class Reply:
    """The answer to a goal or command request: ``{"accepted": bool, "reason": str}``."""

    accepted: bool
    reason: str

    def encode(self) -> bytes:
        return json.dumps({"accepted": self.accepted, "reason": self.reason}).encode()


class Goals:
    """This vehicle's goal (fleet frame, north/east [m]) and the goals of the others."""

    def __init__(self, cfg: ServiceConfig, vehicle_id: str) -> None:
        self.cfg = cfg
        self.id = vehicle_id
        self.goal_m: tuple[float, float] = cfg.vehicle(vehicle_id).goal_m
        self.other_goals: dict[str, tuple[float, float]] = {
            v.id: v.goal_m for v in cfg.vehicles if v.id != vehicle_id
        }
        self.counters: Counter[str] = Counter()

    def validate_goal(self, north_m: float, east_m: float) -> tuple[bool, str]:
        c = self.cfg
        others = dict(self.other_goals)  # a copy: the bus threads update it
        check = check_goal((north_m, east_m), others, c.fleet.geofence, c.law.R_c)
        strict = c.fleet.strict_goal_spacing
        return check.accepted(strict), check.reason(strict)

    def set_goal(self, north_m: float, east_m: float) -> tuple[bool, str]:
        """Check and, if accepted, take the goal; the caller flies and announces it."""
        ok, reason = self.validate_goal(north_m, east_m)
        if not ok:
            self.counters["goal_refused"] += 1
            log.warning("%s: goal refused: %s", self.id, reason)
            return ok, reason
        self.goal_m = (north_m, east_m)
        self.counters["goal_accepted"] += 1
        log.info("%s: new goal (%g, %g) m: %s", self.id, north_m, east_m, reason)
        return ok, reason

    def request(self, payload: bytes) -> tuple[Reply, bool]:
        """A goal request ``{"north_m", "east_m"}``: the reply, and whether the goal changed."""
        try:
            req = _json_object(payload, ("north_m", "east_m"))
            n, e = _number(req, "north_m"), _number(req, "east_m")
        except (ValueError, KeyError, TypeError, OverflowError) as exc:
            self.counters["goal_refused"] += 1
            return Reply(False, f'bad request ({exc}): want {{"north_m", "east_m"}}'), False
        ok, reason = self.set_goal(n, e)
        return Reply(ok, reason), ok

    def announcement(self) -> bytes:
        """What this service puts on its own goal key (at start and on change)."""
        n, e = self.goal_m
        return json.dumps({"north_m": n, "east_m": e}).encode()

    def on_announcement(self, key: str, payload: bytes) -> None:
        """Another vehicle's accepted goal, put on ``fts/<fleet>/goal/<its id>``."""
        vid = key.rsplit("/", 1)[-1]
        if vid == self.id:
            return
        if any(ch in vid for ch in "*$"):  # a put on a wildcard key speaks for nobody
            self.counters["goal_announcement_rejected"] += 1
            return
        try:
            req = json.loads(payload)
            n, e = float(req["north_m"]), float(req["east_m"])
        except (ValueError, KeyError, TypeError):
            self.counters["goal_announcement_rejected"] += 1
            return
        if math.isfinite(n) and math.isfinite(e):
            self.other_goals[vid] = (n, e)


def command_request(payload: bytes) -> tuple[Reply, str | None]:
    """A command request ``{"cmd": ...}``: the reply, and the command to carry out (or None)."""
    try:
        req = _json_object(payload, ("cmd",))
        cmd = req["cmd"]
        if not isinstance(cmd, str):
            raise TypeError(f"cmd must be a string, got {cmd!r}")
    except (ValueError, KeyError, TypeError) as exc:
        return Reply(False, f"bad request ({exc})"), None
    if cmd not in COMMANDS:
        return Reply(False, f"unknown cmd {cmd!r}; known: {', '.join(COMMANDS)}"), None
    return Reply(True, "done" if cmd in IMMEDIATE else "queued"), cmd


def status_document(
    *,
    vehicle_id: str,
    state: str,
    autopilot: str,
    version: tuple[int, int, int] | None,
    mode: str | None,
    armed: bool,
    active: bool,
    streaming: bool,
    last: TickResult | None,
    snapshot: Snapshot | None,
    goal_m: tuple[float, float],
    heartbeat_age_s: float | None,
    position_age_s: float | None,
    neighbour_ages_s: dict[str, float],
    flags: list[str],
    latency_us: list[float],
    counters: dict[str, int],
    goal_source: str = "config",
) -> dict[str, Any]:
    """The status JSON object (docs/service.md); every value JSON-serialisable."""
    goal = goal_m
    pos = None if last is None else {"north_m": last.y_m[0], "east_m": last.y_m[1],
                                      "down_m": last.down_m}  # fmt: skip
    dist = None if last is None else math.hypot(last.y_m[0] - goal[0], last.y_m[1] - goal[1])
    nearest = None
    if snapshot is not None and snapshot.nearest_id is not None:
        nearest = {"id": snapshot.nearest_id, "distance_m": snapshot.nearest_m}
    return {
        "id": vehicle_id,
        "state": state,
        "autopilot": autopilot,
        "version": None if version is None else ".".join(map(str, version)),
        "mode": mode,
        "armed": armed,
        "active": active,
        "streaming": streaming,
        "position": pos,
        "velocity_estimate_mps": None
        if last is None
        else {"north": last.velocity_estimate_mps[0], "east": last.velocity_estimate_mps[1]},
        "goal": {"north_m": goal[0], "east_m": goal[1]},
        "goal_source": goal_source,  # config | resumed (state.dir, after a restart) | request
        "distance_to_goal_m": dist,
        "nearest_neighbour": nearest,
        "neighbours_in_range": 0 if snapshot is None else len(snapshot.ids),
        "link_age_s": {
            "heartbeat": heartbeat_age_s,
            "position": position_age_s,
            "neighbours": neighbour_ages_s,
        },
        "flags": flags,
        "loop_latency_us": percentiles(latency_us),
        "counters": counters,
        "stalled": None if last is None else last.stalled,  # D21
        "stall_time_s": None if last is None else round(last.stall_time_s, 3),
        "guarantee": None if last is None else last.guarantee,  # docs/safety.md
    }


def percentiles(xs: list[float]) -> dict[str, float] | None:
    if not xs:
        return None
    xs = sorted(xs)
    n = len(xs)
    return {
        "p50": round(xs[n // 2], 1),
        "p99": round(xs[min(n - 1, int(0.99 * n))], 1),
        "max": round(xs[-1], 1),
        "n": n,
    }


def age_s(now_s: float, t_s: float) -> float | None:
    return None if not math.isfinite(t_s) else round(now_s - t_s, 3)
