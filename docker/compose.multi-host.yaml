# Hullwatch fleet over three hosts, one Zenoh router per host (the layout of
# tests/integration/test_multi_host.py and docs/deployment.md "Three hosts"):
#
#   host A: router-a, the simulator (3 UAVs, 3 vessels, spreading case) and the monitor
#   host B: router-b and companion 1
#   host C: router-c and companions 2 and 3
#
#   docker build -f docker/Dockerfile -t hullwatch .
#   docker compose -f docker/compose.multi-host.yaml up -d
#   docker compose -f docker/compose.multi-host.yaml attach monitor   (detach: Ctrl-P Ctrl-Q)
#
# A "host" is one network namespace, held by a container that only waits (host-a, host-b,
# host-c); the host's router and other services share it (network_mode: service:host-x), so
# each process reaches its own router on 127.0.0.1:7447 as a Zenoh client, and a router can be
# killed and started again without taking its host's network away. The hosts are wired by
# three point-to-point networks (ab, ac, bc), on which each answers to its name. Routers B and C
# dial A, and C dials B, so the routers form a full mesh; a router that restarts dials out again
# and its clients reconnect. MAVLink crosses hosts: the simulator sends vehicle i's companion link
# over UDP to the i-th --host (host-b, host-c, host-c), port 14540 + i - 1, where the companion
# listens on every interface.
name: hullwatch-multi-host

x-hullwatch: &hullwatch
  image: hullwatch
  build:
    context: ..
    dockerfile: docker/Dockerfile
  init: true
  restart: on-failure

x-router-health: &router-health
  test:
    - CMD
    - python
    - -c
    - import socket; socket.create_connection(("127.0.0.1", 7447), 2).close()
  interval: 2s
  timeout: 3s
  retries: 15
  start_period: 5s

x-host: &host
  <<: *hullwatch
  command: ["python", "-c", "import signal; signal.pause()"]
  restart: unless-stopped

services:
  host-a:
    <<: *host
    networks: [ab, ac]
  host-b:
    <<: *host
    networks: [ab, bc]
  host-c:
    <<: *host
    networks: [ac, bc]

  router-a:
    <<: *hullwatch
    command: ["hullwatch-gcs", "router", "--listen", "tcp/0.0.0.0:7447"]
    network_mode: service:host-a
    healthcheck: *router-health

  router-b:
    <<: *hullwatch
    command:
      - hullwatch-gcs
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --connect
      - tcp/host-a:7447
    network_mode: service:host-b
    healthcheck: *router-health
    depends_on:
      router-a:
        condition: service_healthy

  router-c:
    <<: *hullwatch
    command:
      - hullwatch-gcs
      - router
      - --listen
      - tcp/0.0.0.0:7447
      - --connect
      - tcp/host-a:7447
      - --connect
      - tcp/host-b:7447
    network_mode: service:host-c
    healthcheck: *router-health
    depends_on:
      router-a:
        condition: service_healthy
      router-b:
        condition: service_healthy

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
      - host-b,host-c,host-c
      - --companion-port
      - "14540"
      - --gcs-bind
      - 127.0.0.1:18570
      - --gcs-target
      - 127.0.0.1:14550
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/127.0.0.1:7447
    network_mode: service:host-a
    depends_on:
      router-a:
        condition: service_healthy

  companion-1:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "1"
      - --mavlink
      - udpin:0.0.0.0:14540
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/127.0.0.1:7447
    network_mode: service:host-b
    depends_on:
      router-b:
        condition: service_healthy

  companion-2:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "2"
      - --mavlink
      - udpin:0.0.0.0:14541
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/127.0.0.1:7447
    network_mode: service:host-c
    depends_on: &host-c
      router-c:
        condition: service_healthy

  companion-3:
    <<: *hullwatch
    command:
      - hullwatch-companion
      - --sysid
      - "3"
      - --mavlink
      - udpin:0.0.0.0:14542
      - --autostart
      - --zenoh-mode
      - client
      - --zenoh-connect
      - tcp/127.0.0.1:7447
    network_mode: service:host-c
    depends_on: *host-c

  monitor:
    <<: *hullwatch
    command:
      - hullwatch-gcs
      - monitor
      - --mavlink
      - udpin:127.0.0.1:14550
      - --zenoh-connect
      - tcp/127.0.0.1:7447
    tty: true
    stdin_open: true
    network_mode: service:host-a
    depends_on:
      router-a:
        condition: service_healthy

# Three links between the three hosts (on real machines: the LAN or VPN between them).
networks:
  ab:
    driver: bridge
  ac:
    driver: bridge
  bc:
    driver: bridge
