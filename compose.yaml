# The containerised testbed: device ── device_net ── netem ── edge_net ── edge, plus the mgmt
# network (telemetry + control, never data) with evaluation. Written for docker-compose v1
# (1.29, file format 2.4: cap_add, sysctls, healthchecks, depends_on conditions); `docker
# compose` v2 reads it too. Do not run it by hand: scripts/run-trace.sh (make run-trace) sets
# the variables below, waits for the device and the evaluation, and always runs `down -v`.
#
# Variables (set by scripts/run-trace.sh; defaults are for `config` checks only):
#   ADAPTSLAM_APP_IMAGE / _NETEM_IMAGE / _EVAL_IMAGE   from scripts/build-images.sh --tags
#   ADAPTSLAM_NET_PREFIX   first two octets of the three /24 subnets (default 172.29)
#   ADAPTSLAM_HOST_SHARED  host folder mounted read-only at /shared
#   ADAPTSLAM_HOST_CACHE   host cache (renders) mounted read-only at /cache
#   ADAPTSLAM_HOST_RESULTS host results root mounted read-write at /results
#   ADAPTSLAM_RUN_ID, _SEQUENCE, _POLICY, _MODE, _TRACE, _LINK_SCALE, _TIME_SCALE, _DELAY_MS
version: "2.4"

x-data-path-env: &data-path-env
  ADAPTSLAM_NETS: >-
    device_net=${ADAPTSLAM_NET_PREFIX:-172.29}.1.0/24
    edge_net=${ADAPTSLAM_NET_PREFIX:-172.29}.2.0/24
    mgmt=${ADAPTSLAM_NET_PREFIX:-172.29}.3.0/24

x-volumes: &volumes
  - ${ADAPTSLAM_HOST_SHARED:-./shared-missing}:/shared:ro
  - ${ADAPTSLAM_HOST_CACHE:-./data}:/cache:ro
  - ${ADAPTSLAM_HOST_RESULTS:-./results}:/results

x-health: &health
  interval: 1s
  timeout: 5s
  retries: 120
  start_period: 2s

services:
  evaluation:
    image: ${ADAPTSLAM_EVAL_IMAGE:-adaptslam-eval:missing}
    init: true
    volumes: *volumes
    environment:
      <<: *data-path-env
    networks:
      mgmt: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.3.30"}
    command:
      - adaptslam
      - evaluate
      - --listen
      - tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.30:7448
      - --out
      - /results
      - --until-run-end
      - --timeout
      - ${ADAPTSLAM_EVAL_TIMEOUT_S:-3600}
    healthcheck:
      <<: *health
      test: ["CMD", "healthcheck.sh", "listen", "7448"]

  netem:
    image: ${ADAPTSLAM_NETEM_IMAGE:-adaptslam-netem:missing}
    init: true
    cap_add: [NET_ADMIN]
    sysctls:
      net.ipv4.ip_forward: "1"
    volumes: *volumes
    environment:
      <<: *data-path-env
      ADAPTSLAM_OFFLOAD_OFF: device_net edge_net
      ADAPTSLAM_FORWARD: "1"
    networks:
      device_net: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.1.2"}
      edge_net: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.2.2"}
      mgmt: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.3.2"}
    # the interface names are only known inside the container (entrypoint.sh exports them);
    # netem_shim.py = `adaptslam` that leaves the (read-only) forwarding sysctls alone if set
    command:
      - sh
      - -c
      - >-
        exec python /usr/local/lib/adaptslam/netem_shim.py netem run --up ${ADAPTSLAM_TRACE:-foot1} --down ${ADAPTSLAM_TRACE:-foot1}
        --dev-if $$ADAPTSLAM_IF_DEVICE_NET --edge-if $$ADAPTSLAM_IF_EDGE_NET
        --link-scale ${ADAPTSLAM_LINK_SCALE:-0.01} --time-scale ${ADAPTSLAM_TIME_SCALE:-1}
        --delay-ms ${ADAPTSLAM_DELAY_MS:-20}
        --interval-log /results/${ADAPTSLAM_RUN_ID:-run}/netem-intervals.jsonl
        --mgmt-listen tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.2:7448
        --mgmt-connect tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.30:7448
    depends_on:
      evaluation: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "healthcheck.sh", "shaped", "device_net", "edge_net"]

  edge:
    image: ${ADAPTSLAM_APP_IMAGE:-adaptslam-app:missing}
    init: true
    cap_add: [NET_ADMIN]
    volumes: *volumes
    environment:
      <<: *data-path-env
      ADAPTSLAM_OFFLOAD_OFF: edge_net
      ADAPTSLAM_ROUTES: ${ADAPTSLAM_NET_PREFIX:-172.29}.1.0/24@${ADAPTSLAM_NET_PREFIX:-172.29}.2.2
    networks:
      edge_net: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.2.10"}
      mgmt: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.3.20"}
    command:
      - adaptslam
      - edge
      - --listen
      - tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.2.10:7447
      - --mgmt-connect
      - tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.30:7448
      - --store
      - /results/${ADAPTSLAM_RUN_ID:-run}/edge-store.sqlite
    depends_on:
      netem: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "healthcheck.sh", "listen", "7447"]

  device:
    image: ${ADAPTSLAM_APP_IMAGE:-adaptslam-app:missing}
    init: true
    cap_add: [NET_ADMIN]
    volumes: *volumes
    environment:
      <<: *data-path-env
      ADAPTSLAM_OFFLOAD_OFF: device_net
      ADAPTSLAM_ROUTES: ${ADAPTSLAM_NET_PREFIX:-172.29}.2.0/24@${ADAPTSLAM_NET_PREFIX:-172.29}.1.2
    networks:
      device_net: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.1.10"}
      mgmt: {ipv4_address: "${ADAPTSLAM_NET_PREFIX:-172.29}.3.10"}
    command:
      - adaptslam
      - run
      - --sequence
      - ${ADAPTSLAM_SEQUENCE:-V102}
      - --policy
      - ${ADAPTSLAM_POLICY:-adaptslam}
      - --mode
      - ${ADAPTSLAM_MODE:-stereo}
      - --edge
      - zenoh
      - --realtime
      - --time-scale
      - ${ADAPTSLAM_TIME_SCALE:-1}
      - --out
      - /results/${ADAPTSLAM_RUN_ID:-run}/device
      - --set
      - zenoh.data_connect=[tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.2.10:7447]
      - --set
      - zenoh.mgmt_connect=[tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.30:7448,tcp/${ADAPTSLAM_NET_PREFIX:-172.29}.3.2:7448]
      - --set
      - link.share=${ADAPTSLAM_LINK_SCALE:-0.01}
      # POLICY is both the local-map and the upload policy (fig6 compares both); --policy
      # alone sets only run.policy, so every compose run uploaded with adaptslam before
      - --set
      - upload.policy=${ADAPTSLAM_POLICY:-adaptslam}
      # the trial's seed (Random policy, run): sweeps run trials as seeds 0..N-1
      - --set
      - run.seed=${ADAPTSLAM_SEED:-0}
      - --set
      - selection.seed=${ADAPTSLAM_SEED:-0}
      - --set
      - link.up_trace=${ADAPTSLAM_TRACE:-foot1}
      - --set
      - link.down_trace=${ADAPTSLAM_TRACE:-foot1}
      # a sweep's extra overrides (e.g. an ablation), one KEY=VALUE per line; scripts/stack.py
      # writes the file (empty without any) before the stack starts
      - --set-file
      - /results/${ADAPTSLAM_RUN_ID:-run}/device-sets.txt
    depends_on:
      edge: {condition: service_healthy}
      evaluation: {condition: service_healthy}
    healthcheck:
      <<: *health
      test: ["CMD", "healthcheck.sh", "proc", "adaptslam run"]

networks:
  device_net:
    ipam:
      config: [{subnet: "${ADAPTSLAM_NET_PREFIX:-172.29}.1.0/24"}]
  edge_net:
    ipam:
      config: [{subnet: "${ADAPTSLAM_NET_PREFIX:-172.29}.2.0/24"}]
  mgmt:
    ipam:
      config: [{subnet: "${ADAPTSLAM_NET_PREFIX:-172.29}.3.0/24"}]
