"""Zenoh key expressions of the testbed (DESIGN §6), one function per key, per device id.

Data session (through netem):
    slam/<dev>/kf/up      device → edge   KeyframeUpload
    slam/<dev>/map/ack    device → edge   MapAck (heartbeat + acknowledged map version)
    slam/<dev>/ack        edge → device   KfAck (keyframe ids stored by the edge)
    slam/<dev>/map/down   edge → device   MapDownlink
Management session (never shaped):
    telemetry/<role>/<dev>/<kind>          Telemetry (DROP, express)
    control/<area>/<name>                  queryables, e.g. control/netem/capacity,
                                           control/edge/stats
"""

from __future__ import annotations

import re

_DEVICE_ID = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")
ROLES: tuple[str, ...] = ("device", "edge", "netem")

# Wildcards the edge subscribes to (every device).
KF_UP_ALL = "slam/*/kf/up"
MAP_ACK_ALL = "slam/*/map/ack"
TELEMETRY_ALL = "telemetry/**"
NETEM_CAPACITY = "control/netem/capacity"
EDGE_STATS = "control/edge/stats"


def check_device_id(dev: str) -> str:
    """Return `dev` if it is a valid device id (1–64 chars of [A-Za-z0-9_-]) else ValueError."""
    if not isinstance(dev, str) or not _DEVICE_ID.match(dev):
        raise ValueError(f"device id {dev!r}: expected 1-64 characters of [A-Za-z0-9_-]")
    return dev


def kf_up(dev: str) -> str:
    """Keyframe uploads of device `dev` (device → edge)."""
    return f"slam/{check_device_id(dev)}/kf/up"


def map_ack(dev: str) -> str:
    """Map-version acknowledgements / heartbeats of device `dev` (device → edge)."""
    return f"slam/{check_device_id(dev)}/map/ack"


def ack(dev: str) -> str:
    """Keyframe acknowledgements for device `dev` (edge → device)."""
    return f"slam/{check_device_id(dev)}/ack"


def map_down(dev: str) -> str:
    """Map downlink for device `dev` (edge → device)."""
    return f"slam/{check_device_id(dev)}/map/down"


def telemetry(role: str, dev: str, kind: str) -> str:
    """Telemetry key "telemetry/<role>/<dev>/<kind>" (management session)."""
    if role not in ROLES:
        raise ValueError(f"telemetry role {role!r}: expected one of {ROLES}")
    if not re.match(r"^[a-z_]{1,32}$", kind):
        raise ValueError(f"telemetry kind {kind!r}: expected 1-32 characters of [a-z_]")
    return f"telemetry/{role}/{check_device_id(dev)}/{kind}"


def control(*parts: str) -> str:
    """Control key "control/<part>/<part>..." (queryables on the management session)."""
    for p in parts:
        if not re.match(r"^[A-Za-z0-9_\-]{1,64}$", p):
            raise ValueError(f"control key part {p!r}: expected [A-Za-z0-9_-]")
    return "/".join(("control", *parts))


def device_of(key: str) -> str:
    """Device id in a "slam/<dev>/..." key; ValueError if the key is not of that form."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "slam":
        raise ValueError(f"key {key!r}: expected slam/<device-id>/...")
    return check_device_id(parts[1])
