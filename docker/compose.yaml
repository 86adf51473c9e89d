# Hullwatch fleet in containers: a Zenoh router, the simulator (3 UAVs, 3 vessels, spreading
# case), three companions and the ground-station monitor, on one user-defined network.
#
#   docker build -f docker/Dockerfile -t hullwatch .      (or: docker compose ... up --build)
#   docker compose -f docker/compose.yaml up -d
#   docker compose -f docker/compose.yaml attach monitor  (live table; detach: Ctrl-P Ctrl-Q)
#
# MAVLink: the simulator sends each vehicle's companion link to ONE host (--host), from sockets
# bound to loopback, so the companions share the simulator's network namespace
# (network_mode: service:sim) and listen on 127.0.0.1:14540+i. The simulator's GCS link goes to
# the monitor's container (monitor:14550); its command port listens on sim:18570.
# Zenoh: every process is a client (the monitor a peer) of the router at tcp/router:7447.
name: hullwatch

x-hullwatch: &hullwatch
  image: hullwatch
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: on-failure

services:
  router:
    <<: *hullwatch
    command: ["hullwatch-gcs", "router", "--zenoh-listen", "tcp/0.0.0.0:7447"]
    networks: [fleet]
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - import socket; socket.create_connection(("127.0.0.1", 7447), 2).close()
      interval: 2s
      timeout: 3s
      retries: 15
      start_period: 5s

  sim:
    <<: *hullwatch
    command:
      - hullwatch-sim
      - --vehicles
      - "3"
      - --case
      - spread
      - --speedup
      - "1"
      - --host
      - 127.0.0.1
      - --companion-port
      - "14540"
      - --gcs-bind
      - 0.0.0.0:18570
      - --gcs-target
      - monitor:14550
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
    networks: [fleet]
    depends_on:
      router:
        condition: service_healthy

  companion-1:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "1"
      - --mavlink
      - udpin:127.0.0.1:14540
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
    network_mode: service:sim
    depends_on: &companion-deps
      router:
        condition: service_healthy
      sim:
        condition: service_started

  companion-2:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "2"
      - --mavlink
      - udpin:127.0.0.1:14541
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
    network_mode: service:sim
    depends_on: *companion-deps

  companion-3:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "3"
      - --mavlink
      - udpin:127.0.0.1:14542
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/router:7447
    network_mode: service:sim
    depends_on: *companion-deps

  monitor:
    <<: *hullwatch
    command:
      - hullwatch-gcs
      - monitor
      - --mavlink
      - udpin:0.0.0.0:14550
      - --zenoh-connect
      - tcp/router:7447
    # The live table needs a terminal: see it with `docker compose ... attach monitor`.
    tty: true
    stdin_open: true
    networks: [fleet]
    depends_on:
      router:
        condition: service_healthy

networks:
  fleet:
    driver: bridge
