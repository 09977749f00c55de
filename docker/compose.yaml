# A Zenoh router, the flexstate daemon and a replay client, wired through the router in
# client mode (no multicast: Docker networks do not carry it).
#   docker compose -f docker/compose.yaml up --build
# The replay's report lands in docker/out/report.json. Not run on the development machines
# (no Docker engine there); see README.
services:
  router:
    # Keep the router's version with the eclipse-zenoh the package installs.
    image: eclipse/zenoh:${ZENOH_VERSION:-1.10.2}
    restart: unless-stopped
    ports:
      - "7447:7447"

  daemon:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: flexstate
    command: ["serve", "--mode", "client", "--connect", "tcp/router:7447"]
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
        flexstate replay /tmp/data --mode client --connect tcp/router:7447
        --connect-timeout 120 --report /out/report.json
    volumes:
      - ./out:/out
