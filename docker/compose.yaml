# A Zenoh router, the flexstate daemon and a replay client, wired through the router in
# client mode over mutual TLS, with the router's access control on (README: A secured
# deployment). Make the keys first, naming the router as the containers reach it:
#   flexstate keys docker/keys --router tls/router:7447
#   docker compose -f docker/compose.yaml up --build
# The replay's report lands in docker/out/report.json. Each container gets its own role's
# configuration only (the file holds the role's certificate, key and the CA's certificate),
# read-only; ca.key and the other roles' keys are mounted nowhere, and docker/keys/ is never
# copied into the image (Dockerfile.dockerignore). Not run on the development machines (no
# Docker engine there); the same configs are tested with `flexstate router` instead, and
# this file's mounts by tests/service/test_docker.py.
services:
  router:
    # The upstream router, with the configuration `flexstate router` uses. Keep its version
    # with the eclipse-zenoh the package installs.
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    restart: unless-stopped
    command: ["-c", "/keys/router.json5"]
    volumes:
      - ./keys/router.json5:/keys/router.json5:ro
    ports:
      - "7447:7447"

  daemon:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: flexstate
    command: ["serve", "--zenoh-config", "/keys/daemon.json5"]
    volumes:
      - ./keys/daemon.json5:/keys/daemon.json5:ro
    depends_on:
      - router
    restart: unless-stopped

  replay:
    image: flexstate
    depends_on:
      - daemon
    entrypoint: ["sh", "-c"]
    # Simulate a few sequences, then replay them at 1000 frames/s through the router; the
    # replay waits up to 120 s for the daemon to come up.
    command:
      - >-
        flexstate simulate dynamic -n 6 -o /tmp/data --seed 1 &&
        flexstate replay /tmp/data --zenoh-config /keys/replay.json5
        --connect-timeout 120 --report /out/report.json
    volumes:
      - ./keys/replay.json5:/keys/replay.json5:ro
      - ./out:/out
