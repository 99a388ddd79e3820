"""`--edge zenoh`: the device's EdgeLink over a real Zenoh data session to `adaptslam edge`.

The data session connects to cfg.zenoh.data_connect (through netem in the container setup);
the oracle capacity comes from netem's `control/netem/capacity` queryable on the management
session (cfg.zenoh.mgmt_connect/listen) when one is configured. Ack timing and windows use the
sequence time the device passes to tick(); the delivery-rate estimate uses wall time.
"""

from __future__ import annotations

import time
from typing import Any

from device.uploader import CameraInfo, Uploader
from wire.session import NetemCapacityOracle, open_session
from wire.telemetry import TelemetrySink
from wire.transport import ZenohEndpoint


class ZenohEdgeLink(Uploader):
    """Uploader that owns its Zenoh sessions and endpoint (closed by close())."""

    def __init__(self, data_session: Any, mgmt_session: Any | None, camera: CameraInfo,
                 **kwargs: Any):
        oracle = NetemCapacityOracle(mgmt_session, "up").capacity_bps if mgmt_session else None
        self._data, self._mgmt = data_session, mgmt_session
        self.endpoint = ZenohEndpoint(data_session, oracle=oracle)
        t0 = time.monotonic()
        super().__init__(self.endpoint, camera, clock=lambda: time.monotonic() - t0, **kwargs)

    def drain(self, until_s: float, step_s: float = 0.05) -> None:
        """Keep ticking in wall time until every sent keyframe is acked or `until_s` passes."""
        t = self._now
        while t < until_s and (self.in_flight or self.candidates()):
            time.sleep(step_s)
            t += step_s
            self.tick(t)

    def close(self) -> None:
        """Close the endpoint and the sessions."""
        self.endpoint.close()
        self._data.close()
        if self._mgmt is not None:
            self._mgmt.close()


def open_zenoh_edge_link(cfg: Any, camera: CameraInfo,
                         telemetry: TelemetrySink | None = None) -> ZenohEdgeLink:
    """EdgeLink to a running edge from adaptslam.config.Config (zenoh, upload, link sections)."""
    z = cfg.zenoh
    if not z.data_connect and not z.data_listen:
        raise ValueError("zenoh.data_connect: set the edge endpoint, e.g. "
                         "zenoh.data_connect=[tcp/10.0.2.2:7447]")
    data = open_session(z.data_listen, z.data_connect)
    mgmt = open_session(z.mgmt_listen, z.mgmt_connect) if (z.mgmt_listen or z.mgmt_connect) \
        else None
    return ZenohEdgeLink(data, mgmt, camera, device_id=z.device_id,
                         window_s=cfg.upload.window_s, share=cfg.link.share,
                         budget=cfg.upload.budget, policy_name=cfg.upload.policy,
                         selection_cfg=cfg.selection,
                         inertial=cfg.run.mode == "stereo-inertial", telemetry=telemetry)
