# Override for compose.yaml: replaces the SLAM programs by docker/path_probe.py (device sends
# PROBE_COUNT × 40 KB with Zenoh BLOCK to the edge through netem, which runs for real) to prove
# routing + shaping without the SLAM stack. Used by scripts/run-trace.sh --probe.
version: "2.4"
services:
  evaluation:
    command:
      - python
      - -c
      - "import time; from wire.session import open_session;
         s = open_session(['tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.30:7448'], []); time.sleep(1e9)"
  edge:
    volumes: ["./docker:/probe:ro"]
    command:
      - python
      - /probe/path_probe.py
      - recv
      - --listen
      - tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.2.10:7447
      - --count
      - ${ADAPTSLAM_PROBE_COUNT:-50}
      - --out
      - /results/${ADAPTSLAM_RUN_ID:-run}/probe-recv.json
  device:
    volumes: ["./docker:/probe:ro"]
    command:
      - python
      - /probe/path_probe.py
      - send
      - --connect
      - tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.2.10:7447
      - --count
      - ${ADAPTSLAM_PROBE_COUNT:-50}
      - --out
      - /results/${ADAPTSLAM_RUN_ID:-run}/probe-send.json
    healthcheck:
      test: ["CMD", "healthcheck.sh", "proc", "path_probe.py"]
