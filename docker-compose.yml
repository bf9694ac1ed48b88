# Pomona on one host (or several: point POMONA_ZENOH_CONNECT at the router's address).
#   docker compose up                      # CPU perception (.env sets COMPOSE_PROFILES=cpu)
#   COMPOSE_PROFILES=gpu docker compose up # perception on an NVIDIA GPU instead
# Every service runs in client mode and reaches the others through the zenoh router.
# tests/test_compose.py runs each service's exact command and environment outside Docker.

x-pomona: &pomona
  image: pomona:latest
  build: { context: ., dockerfile: Dockerfile }
  init: true
  ipc: host   # zenoh shared memory between containers on this host
  restart: unless-stopped
  depends_on: [router]
  environment: &env
    POMONA_ZENOH_CONFIG: /app/deploy/zenoh/compose-client.json5
    POMONA_ZENOH_MODE: client
    POMONA_ZENOH_CONNECT: tcp/router:7447
    POMONA_ZENOH_MULTICAST: "0"
    MUJOCO_GL: osmesa

services:
  router:
    # Pinned to the version of the eclipse-zenoh Python binding in pyproject.toml.
    image: eclipse/zenoh:1.10.2
    init: true
    restart: unless-stopped
    ports: ["7447:7447"]
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]

  sim:
    <<: *pomona
    command: ["pomona", "sim", "--robot-id", "orchard1", "--seed", "1"]

  camera:
    <<: *pomona
    command: ["pomona", "camera", "--robot-id", "orchard1", "--driver", "sim"]

  perception:
    <<: *pomona
    profiles: ["cpu"]
    command: ["pomona", "perception", "--robot-id", "orchard1", "--device", "cpu"]

  perception-gpu:
    <<: *pomona
    profiles: ["gpu"]
    command: ["pomona", "perception", "--robot-id", "orchard1", "--device", "cuda"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]

  planner:
    <<: *pomona
    # The station of the twin's scene (seed 1), as `pomona up` passes it (pomona/launch.py: station_flags);
    # tests/test_compose.py checks these numbers against the scene. On the real robot, measure them.
    command: ["pomona", "planner", "--robot-id", "orchard1",
              "--base-xyz", "0.0", "0.0", "0.75", "--base-yaw", "1.570796", "--box-xyz", "0.35", "0.0", "0.76",
              "--platform-centre-xy", "0.10", "-0.15", "--platform-half", "0.42", "0.40"]

  arm:
    <<: *pomona
    command: ["pomona", "arm", "--robot-id", "orchard1", "--driver", "sim"]

  orchestrator:
    <<: *pomona
    volumes: ["./runs:/app/runs"]
    command: ["pomona", "orchestrator", "--robot-id", "orchard1", "--records", "/app/runs/attempts.jsonl", "--judge",
              "--home-joints", "1.401,1.19,2.279,-0.16,1.303,2.335", "--base-xyz", "0.0,0.0,0.75"]
