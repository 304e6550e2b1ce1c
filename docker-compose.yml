# The mesh across containers: one Zenoh router, every service in client mode against it,
# and a one-shot mission. Outputs land in ./runs/compose/ on the host.
#   docker compose up --build --exit-code-from mission   # the ten laps; everything stops after the mission
#   WHEELMESH_LAPS=1 docker compose up --build --exit-code-from mission   # one lap
#   docker compose down                  # removes the containers (the recorder finalises its .rrd)
x-service: &service
  build: .
  image: wheelmesh:latest
  init: true  # signals reach the Python process, so it shuts down cleanly
  # A service that dies is started again, as `wheelmesh up` does (a clean exit is final);
  # each restart continues where it can: see the README's "Faults and what survives them".
  restart: on-failure:3
  volumes:
    - ./runs:/app/runs
  depends_on:
    - router

services:
  router:
    build: .
    image: wheelmesh:latest
    init: true
    restart: on-failure:3
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  sim:
    <<: *service
    command: ["sim", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
              "--lockstep", "--realtime-factor", "0"]

  odometry:
    <<: *service
    command: ["odometry", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
              "--checkpoint", "runs/compose/odometry.checkpoint"]

  controller:
    <<: *service
    command: ["controller", "--zenoh-mode", "client", "--connect", "tcp/router:7447", "--mode", "open-loop"]

  markers:
    <<: *service
    command: ["markers", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
              "--file", "runs/compose/markers.jsonl"]

  recorder:
    <<: *service
    command: ["recorder", "--zenoh-mode", "client", "--connect", "tcp/router:7447",
              "--save", "runs/compose/mission.rrd"]

  mission:
    <<: *service
    restart: "no"
    depends_on: [router, sim, odometry, controller, markers, recorder]
    command: ["mission", "boxes", "--laps", "${WHEELMESH_LAPS:-10}", "--zenoh-mode", "client",
              "--connect", "tcp/router:7447",
              "--run-dir", "runs/compose"]
