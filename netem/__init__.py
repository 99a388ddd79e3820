"""netem: the trace-driven router between the device and edge networks (DESIGN §5, issue 6).

Small composable stages:
- `netem.schedule` (pure): trace clock (start/stop/seek) and per-direction rate changes;
- `netem.tc`: HTB shaper per egress interface, one persistent `tc -force -batch -`;
- `netem.delay`: NFQUEUE delay stage (user space, in order) + iptables loss/queue rules,
  used when the kernel has no `netem` qdisc (detected at start-up);
- `netem.router`: the service tying them together, with interval records and Zenoh
  telemetry/control; `netem.cli`: `adaptslam netem run|fidelity`;
- `netem.nsutil`, `netem.probes`, `netem.fidelity`: namespaces, traffic endpoints and the
  fidelity benchmark (`adaptslam bench netem`).
"""
