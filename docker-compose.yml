# The mesh across containers, secure by default: every service connects with its own
# certificate over mutual TLS as a client of one router, which enforces the access rules;
# the services run as an unprivileged user, each mounting read-only only its own
# certificate and key and the CA's certificate; the router's port is published on the
# host's loopback only. Outputs land in ./runs/compose/.
#   docker compose up --build --exit-code-from mission   # the ten laps; everything stops after the mission
#   WHEELMESH_LAPS=1 docker compose up --build --exit-code-from mission   # one lap
#   docker compose down                  # removes the containers (the recorder finalises its .rrd)
# On the first start the router writes the secrets into ./secrets (no CA key is kept: to
# add a role, delete ./secrets and start again), hands them and ./runs/compose to the
# services' user and drops to it; the others wait for its health check.
#   docker compose --profile ros2 up --build   # with the ROS 2 bridge on the host's network (DDS discovery)
# From the host, e.g. a read-only tap: any command with --secure secrets --connect tls/127.0.0.1:7447.
# Across hosts, a share of the services per host (docs/deploy.md): on the hub's host A,
#   WHEELMESH_HOST=<A's address> docker compose up router sim
# and on another, with a copy of A's ./secrets owned by 1000:1000,
#   WHEELMESH_HUB=tls/<A's address>:7447 docker compose up --no-deps odometry controller ...
x-service: &service
  build: .
  image: wheelmesh:latest
  init: true  # signals reach the Python process, so it shuts down cleanly
  # Time to finish after SIGTERM before a SIGKILL (compose's default is 10 s): the Rerun
  # recorder finalises its .rrd and draws the PNG, which takes seconds on a loaded machine.
  stop_grace_period: 30s
  user: "1000:1000"  # unprivileged, as the image's USER
  # A service that dies is started again, as `wheelmesh up` does (a clean exit is final);
  # each restart continues where it can: see docs/faults.md.
  restart: on-failure:3
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *service
    user: "0:0"  # only to write the secrets and hand them over: it runs as 1000:1000 before it listens
    depends_on: {}
    command: ["router", "--secure", "/secrets", "--listen", "tls/0.0.0.0:7447", "--make-secrets",
              "--host", "${WHEELMESH_HOST:-127.0.0.1}", "--run-as", "1000:1000", "--hand-over", "/app/runs/compose"]
    volumes:
      - ./runs:/app/runs
      - ./secrets:/secrets
    healthcheck:  # listening: the secrets are there
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 1)"]
      interval: 1s
      timeout: 3s
      retries: 120
    ports:
      # The host's port, on its loopback: WHEELMESH_PORT if 7447 is taken, WHEELMESH_HOST for
      # the address other hosts reach (which the secrets then name too).
      - "${WHEELMESH_HOST:-127.0.0.1}:${WHEELMESH_PORT:-7447}:7447"

  sim:
    <<: *service
    command: ["sim", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}",
              "--lockstep", "--realtime-factor", "0"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/sim.pem:/secrets/sim.pem:ro
      - ./secrets/sim.key:/secrets/sim.key:ro

  odometry:
    <<: *service
    command: ["odometry", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/odometry.pem:/secrets/odometry.pem:ro
      - ./secrets/odometry.key:/secrets/odometry.key:ro

  controller:
    <<: *service
    command: ["controller", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}",
              "--mode", "open-loop"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/controller.pem:/secrets/controller.pem:ro
      - ./secrets/controller.key:/secrets/controller.key:ro

  markers:
    <<: *service
    command: ["markers", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}",
              "--file", "runs/compose/markers.jsonl"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/markers.pem:/secrets/markers.pem:ro
      - ./secrets/markers.key:/secrets/markers.key:ro

  recorder:
    <<: *service
    command: ["recorder", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}",
              "--save", "runs/compose/mission.rrd"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/recorder.pem:/secrets/recorder.pem:ro
      - ./secrets/recorder.key:/secrets/recorder.key:ro

  mission:
    <<: *service
    restart: "no"
    depends_on:
      router: {condition: service_healthy}
      sim: {condition: service_started}
      odometry: {condition: service_started}
      controller: {condition: service_started}
      markers: {condition: service_started}
      recorder: {condition: service_started}
    command: ["mission", "boxes", "--laps", "${WHEELMESH_LAPS:-10}", "--secure", "/secrets",
              "--zenoh-mode", "client", "--connect", "${WHEELMESH_HUB:-tls/router:7447}", "--run-dir", "runs/compose"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/mission.pem:/secrets/mission.pem:ro
      - ./secrets/mission.key:/secrets/mission.key:ro

  # The ROS 2 bridge (`docker compose --profile ros2 up`): an image with the ros2 extra, on
  # the host's network so that ROS 2 nodes there discover it; it reaches the router by the
  # host's published port. To drive from ROS, start the services without the controller
  # and the mission (docs: the README's "ROS 2").
  ros2:
    <<: *service
    profiles: ["ros2"]
    build:
      context: .
      args:
        EXTRAS: "--extra ros2"
    image: wheelmesh-ros2:latest
    network_mode: host
    command: ["ros2", "--secure", "/secrets", "--zenoh-mode", "client", "--connect",
              "tls/${WHEELMESH_HOST:-127.0.0.1}:${WHEELMESH_PORT:-7447}"]
    volumes:
      - ./runs:/app/runs
      - ./secrets/ca.pem:/secrets/ca.pem:ro
      - ./secrets/ros2.pem:/secrets/ros2.pem:ro
      - ./secrets/ros2.key:/secrets/ros2.key:ro
