# A virtual microgrid: one plant and four DG controller nodes, each its own container,
# talking CAN, with a candump-style logger per bus. Before the first run, make the
# installation secret every service reads (mounted read-only, passed as --secret-file):
#   dcmg secret new ./secrets/installation
# Two ways to share the bus:
#   - on a Linux host with SocketCAN:  sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
#     (and vcan1), then  docker compose up --exit-code-from plant  (host network, socketcan);
#   - on hosts without vcan:  DCMG_INTERFACE=dcmg-loopback DCMG_CAN=/bus/can.sock DCMG_HIL=/bus/hil.sock
#     docker compose --profile loopback up --exit-code-from plant  (the loopback hub is a service).
# The scenario is DCMG_SCENARIO (default builtin:paper_10s; a file under ./out is /out/… inside).
# `up` returns with the plant's exit status once the scenario has run; then
#   docker compose run --rm report          # metrics.md, run.png, summary.json, run.rrd, can.asc/.blf
#   docker compose --profile viewer up viewer   # rerun's web viewer on http://localhost:9090
# all in ./out/compose. Nodes are healthy once their status frames say Ready (or Running),
# and the plant starts only then (and waits for every node's heartbeat on the bus itself).
name: dcmg-hil

x-env: &env
  DCMG_SCENARIO: ${DCMG_SCENARIO:-builtin:paper_10s}
  DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
  DCMG_CAN: ${DCMG_CAN:-vcan1}
  DCMG_HIL: ${DCMG_HIL:-vcan0}
  DCMG_SECRET_FILE: /run/secrets/installation
  DCMG_RECORDING: dcmg-compose

x-dcmg: &dcmg
  image: dcmg-hil:latest
  build: .
  network_mode: host
  volumes:
    - gains:/gains
    - bus:/bus
    - ./out:/out
  secrets:
    - installation
  environment:
    <<: *env

# Starts after the design and, in the loopback profile, once the hub's sockets exist.
x-after-design: &after-design
  design:
    condition: service_completed_successfully
  hub:
    condition: service_healthy
    required: false

x-node: &node
  <<: *dcmg
  depends_on:
    <<: *after-design
  restart: on-failure:3
  entrypoint:
    - sh
    - -c
    - >-
      rm -f /out/compose/node$${NODE_ID}.health;
      exec dcmg node --id $${NODE_ID} --gains /gains/node$${NODE_ID}.json
      --secret-file /run/secrets/installation --report /out/compose/node$${NODE_ID}.report.json
      --health-file /out/compose/node$${NODE_ID}.health --rrd /out/compose/rrd_parts/node$${NODE_ID}.rrd --recording-id $${DCMG_RECORDING}
      --interface $${DCMG_INTERFACE} --channel $${DCMG_CAN} --hil-channel $${DCMG_HIL}
  healthcheck:
    # healthy = this node's last status frame said Ready or Running (the node keeps that in
    # its --health-file; a shell test, since a Python listener per check and node costs a
    # process start every 5 s each — `dcmg nodes` shows the same from the bus)
    test: ["CMD-SHELL", "grep -Eqx 'READY|RUNNING' /out/compose/node$${NODE_ID}.health"]
    interval: 5s
    timeout: 60s
    retries: 3
    start_period: 300s

x-logger: &logger
  <<: *dcmg
  depends_on:
    <<: *after-design
  # python-can's logger closes its file cleanly on SIGINT (KeyboardInterrupt), not on SIGTERM
  stop_signal: SIGINT
  healthcheck:
    test: ["CMD-SHELL", "test -f /out/compose/bus-$${BUS}.log"]
    interval: 2s
    timeout: 10s
    retries: 30

services:
  design:
    <<: *dcmg
    # a fresh run folder, then the gains (certified) into the shared volume
    entrypoint:
      - sh
      - -c
      - rm -rf /out/compose && mkdir -p /out/compose/rrd_parts && exec dcmg design --out /gains --quiet

  hub:
    <<: *dcmg
    profiles: ["loopback"]
    restart: on-failure:3
    entrypoint:
      - sh
      - -c
      - exec python -m dcmg.runtime.loopback "$${DCMG_CAN}" "$${DCMG_HIL}" --stats /out/compose/hub.json
    healthcheck:
      test: ["CMD-SHELL", "test -S \"$${DCMG_CAN}\" && test -S \"$${DCMG_HIL}\""]
      interval: 2s
      timeout: 10s
      retries: 30

  log-can:
    <<: *logger
    environment:
      <<: *env
      BUS: can
    entrypoint:
      - sh
      - -c
      - exec python -m can.logger -i $${DCMG_INTERFACE} -c $${DCMG_CAN} -f /out/compose/bus-can.log

  log-hil:
    <<: *logger
    environment:
      <<: *env
      BUS: hil
    entrypoint:
      - sh
      - -c
      - exec python -m can.logger -i $${DCMG_INTERFACE} -c $${DCMG_HIL} -f /out/compose/bus-hil.log

  plant:
    <<: *dcmg
    restart: "no"
    depends_on:
      dg1: {condition: service_healthy}
      dg2: {condition: service_healthy}
      dg3: {condition: service_healthy}
      dg4: {condition: service_healthy}
      log-can: {condition: service_healthy}
      log-hil: {condition: service_healthy}
    entrypoint:
      - sh
      - -c
      - >-
        exec dcmg plant --gains /gains --scenario $${DCMG_SCENARIO} --out /out/compose
        --secret-file /run/secrets/installation
        --rrd /out/compose/rrd_parts/plant.rrd --recording-id $${DCMG_RECORDING}
        --interface $${DCMG_INTERFACE} --channel $${DCMG_CAN} --hil-channel $${DCMG_HIL}

  dg1:
    <<: *node
    environment:
      <<: *env
      NODE_ID: "1"
  dg2:
    <<: *node
    environment:
      <<: *env
      NODE_ID: "2"
  dg3:
    <<: *node
    environment:
      <<: *env
      NODE_ID: "3"
  dg4:
    <<: *node
    environment:
      <<: *env
      NODE_ID: "4"

  # After `up`: the run folder's metrics, plot, summary, Vector logs and merged recording.
  report:
    <<: *dcmg
    profiles: ["report"]
    restart: "no"
    entrypoint:
      - sh
      - -c
      - >-
        exec dcmg report /out/compose --gains /gains --scenario $${DCMG_SCENARIO}
        --log /out/compose/bus-hil.log --log /out/compose/bus-can.log --recording-id $${DCMG_RECORDING}
        --interface $${DCMG_INTERFACE} --channel $${DCMG_CAN} --hil-channel $${DCMG_HIL}

  # rerun's own web viewer on the run's recording: http://localhost:9090
  viewer:
    image: dcmg-hil:latest
    build: .
    profiles: ["viewer"]
    volumes:
      - ./out:/out:ro
    ports:
      - "9090:9090"
      - "9876:9876"
    entrypoint:
      - rerun
      - --serve-web
      - --bind
      - 0.0.0.0
      - --web-viewer-port
      - "9090"
      - --port
      - "9876"
      - /out/compose/run.rrd
      - /out/compose/run.rbl

secrets:
  installation:
    file: ./secrets/installation

volumes:
  gains:
  bus:
