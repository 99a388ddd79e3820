"""The router's management plane: a Zenoh session on the management network (never shaped).

Publishes telemetry through `wire.telemetry.ZenohTelemetrySink` (role "netem", DROP,
express) and answers two queryables (msgpack payloads):
- `control/netem/capacity` (`wire.keys.NETEM_CAPACITY`) → the router's `state()`:
  {up_bps, down_bps (raw trace capacity before the share), share, t_s, applied_up_bps,
  applied_down_bps, path, running} — what `wire.session.NetemCapacityOracle` reads;
- `control/netem/cmd` with {"cmd": "start"|"stop"|"seek", "t_s": float} → {"ok": bool, ...};
  valid commands are handed to `on_command` (the router's queue), bad ones counted.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

COMMANDS = ("start", "stop", "seek")


def check_command(cmd: Any) -> dict[str, Any]:
    """A validated control command, else ValueError naming what is wrong."""
    if not isinstance(cmd, dict) or cmd.get("cmd") not in COMMANDS:
        raise ValueError(f"bad command {cmd!r}: expected {{'cmd': one of {COMMANDS}}}")
    if cmd["cmd"] == "seek":
        t = cmd.get("t_s")
        if not isinstance(t, int | float) or isinstance(t, bool) or t < 0:
            raise ValueError(f"seek needs t_s ≥ 0 (seconds), got {t!r}")
    return cmd


class ManagementPlane:
    """Zenoh session + telemetry sink + queryables; `close()` undeclares everything."""

    def __init__(self, listen: list[str], connect: list[str], device_id: str,
                 state: Callable[[], dict[str, Any]],
                 on_command: Callable[[dict[str, Any]], None]) -> None:
        import msgpack

        from wire import keys
        from wire.session import open_session
        from wire.telemetry import ZenohTelemetrySink

        self.bad_commands = 0
        self.session = open_session(listen, connect)
        self.sink = ZenohTelemetrySink(self.session, "netem", device_id)

        def on_capacity(q: Any) -> None:
            q.reply(q.key_expr, msgpack.packb(state()))

        def on_cmd(q: Any) -> None:
            try:
                raw = q.payload.to_bytes() if q.payload is not None else b""
                cmd = check_command(msgpack.unpackb(raw) if raw else None)
                on_command(cmd)
                q.reply(q.key_expr, msgpack.packb({"ok": True, **state()}))
            except (ValueError, TypeError, msgpack.UnpackException) as e:
                self.bad_commands += 1
                q.reply(q.key_expr, msgpack.packb({"ok": False, "error": str(e)}))

        self._decls = [self.session.declare_queryable(keys.NETEM_CAPACITY, on_capacity),
                       self.session.declare_queryable(keys.control("netem", "cmd"), on_cmd)]

    def emit(self, kind: str, seq_time_s: float, payload: dict[str, Any]) -> None:
        """Publish one telemetry record (DROP: never blocks)."""
        self.sink.emit(kind, seq_time_s, payload)

    def close(self) -> None:
        """Undeclare queryables and publishers, close the session."""
        for d in self._decls:
            d.undeclare()
        self.sink.close()
        self.session.close()
