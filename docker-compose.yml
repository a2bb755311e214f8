# A virtual microgrid: one plant and four DG controller nodes, each its own container,
# talking CAN. Two ways to share the bus:
#   - on a Linux host with SocketCAN:  sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0
#     (and vcan1), then  docker compose up  (host network, interface socketcan);
#   - on hosts without vcan:  DCMG_INTERFACE=dcmg-loopback DCMG_CAN=/bus/can.sock DCMG_HIL=/bus/hil.sock
#     docker compose --profile loopback up  (the loopback hub runs as a service).
# The commands are the same dcmg subcommands the tests run.
name: dcmg-hil

x-dcmg: &dcmg
  image: dcmg-hil:latest
  build: .
  network_mode: host
  volumes:
    - gains:/gains
    - bus:/bus
    - ./out:/out
  environment:
    DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
    DCMG_CAN: ${DCMG_CAN:-vcan1}
    DCMG_HIL: ${DCMG_HIL:-vcan0}
    DCMG_SECRET_FILE: /gains/secret   # the installation secret, made once by the design service

x-node: &node
  <<: *dcmg
  depends_on:
    design:
      condition: service_completed_successfully
  entrypoint: ["sh", "-c", "exec dcmg node --id $${NODE_ID} --gains /gains/node$${NODE_ID}.json --interface $${DCMG_INTERFACE} --channel $${DCMG_CAN} --hil-channel $${DCMG_HIL}"]

services:
  design:
    <<: *dcmg
    entrypoint: ["sh", "-c", "test -e /gains/secret || dcmg secret new /gains/secret; exec dcmg design --out /gains --quiet"]

  hub:
    <<: *dcmg
    profiles: ["loopback"]
    entrypoint: ["python", "-m", "dcmg.runtime.loopback", "/bus/can.sock", "/bus/hil.sock"]

  plant:
    <<: *dcmg
    depends_on:
      design:
        condition: service_completed_successfully
    entrypoint: ["sh", "-c", "exec dcmg plant --gains /gains --scenario builtin:paper_10s --out /out/compose --interface $${DCMG_INTERFACE} --channel $${DCMG_CAN} --hil-channel $${DCMG_HIL}"]

  dg1:
    <<: *node
    environment:
      NODE_ID: "1"
      DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
      DCMG_CAN: ${DCMG_CAN:-vcan1}
      DCMG_HIL: ${DCMG_HIL:-vcan0}
      DCMG_SECRET_FILE: /gains/secret
  dg2:
    <<: *node
    environment:
      NODE_ID: "2"
      DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
      DCMG_CAN: ${DCMG_CAN:-vcan1}
      DCMG_HIL: ${DCMG_HIL:-vcan0}
      DCMG_SECRET_FILE: /gains/secret
  dg3:
    <<: *node
    environment:
      NODE_ID: "3"
      DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
      DCMG_CAN: ${DCMG_CAN:-vcan1}
      DCMG_HIL: ${DCMG_HIL:-vcan0}
      DCMG_SECRET_FILE: /gains/secret
  dg4:
    <<: *node
    environment:
      NODE_ID: "4"
      DCMG_INTERFACE: ${DCMG_INTERFACE:-socketcan}
      DCMG_CAN: ${DCMG_CAN:-vcan1}
      DCMG_HIL: ${DCMG_HIL:-vcan0}
      DCMG_SECRET_FILE: /gains/secret

volumes:
  gains:
  bus:
