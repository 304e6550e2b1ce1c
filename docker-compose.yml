# The mesh across containers, secure by default: every service connects with its own
# certificate over mutual TLS as a client of one router, which enforces the access rules;
# the services run as an unprivileged user and mount the secrets read-only; the router's
# port is published on the host's loopback only. Outputs land in ./runs/compose/.
#   docker compose run --rm secrets      # once: ./secrets (`wheelmesh secure init`), ./runs/compose
#   docker compose up --build --exit-code-from mission   # the ten laps; everything stops after the mission
#   WHEELMESH_LAPS=1 docker compose up --build --exit-code-from mission   # one lap
#   docker compose down                  # removes the containers (the recorder finalises its .rrd)
# From the host, e.g. a read-only tap: any command with --secure secrets --connect tls/127.0.0.1:7447.
x-service: &service
  build: .
  image: wheelmesh:latest
  init: true  # signals reach the Python process, so it shuts down cleanly
  user: "1000:1000"  # unprivileged, as the image's USER
  # A service that dies is started again, as `wheelmesh up` does (a clean exit is final);
  # each restart continues where it can: see the README's "Faults and what survives them".
  restart: on-failure:3
  volumes:
    - ./runs:/app/runs
    - ./secrets:/secrets:ro
  depends_on:
    - router

services:
  # One-shot, not part of `up` (a container that exits ends `up --exit-code-from`): it
  # creates the secrets unless they exist, and hands them and the run directory to the
  # services' user.
  secrets:
    profiles: ["setup"]
    build: .
    image: wheelmesh:latest
    init: true
    user: "0:0"  # only to hand what it creates to the services' user
    entrypoint: ["sh", "-c"]
    command: ["test -f /secrets/ca.pem || wheelmesh secure init /secrets; mkdir -p /app/runs/compose
               && chown -R 1000:1000 /secrets /app/runs/compose"]
    volumes:
      - ./runs:/app/runs
      - ./secrets:/secrets

  router:
    <<: *service
    depends_on: []
    command: ["router", "--secure", "/secrets", "--listen", "tls/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:${WHEELMESH_PORT:-7447}:7447"  # the host's port: WHEELMESH_PORT if 7447 is taken

  sim:
    <<: *service
    command: ["sim", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "tls/router:7447",
              "--lockstep", "--realtime-factor", "0"]

  odometry:
    <<: *service
    command: ["odometry", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "tls/router:7447",
              "--checkpoint", "runs/compose/odometry.checkpoint"]

  controller:
    <<: *service
    command: ["controller", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "tls/router:7447",
              "--mode", "open-loop"]

  markers:
    <<: *service
    command: ["markers", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "tls/router:7447",
              "--file", "runs/compose/markers.jsonl"]

  recorder:
    <<: *service
    command: ["recorder", "--secure", "/secrets", "--zenoh-mode", "client", "--connect", "tls/router:7447",
              "--save", "runs/compose/mission.rrd"]

  mission:
    <<: *service
    restart: "no"
    depends_on: [router, sim, odometry, controller, markers, recorder]
    command: ["mission", "boxes", "--laps", "${WHEELMESH_LAPS:-10}", "--secure", "/secrets",
              "--zenoh-mode", "client", "--connect", "tls/router:7447", "--run-dir", "runs/compose"]
