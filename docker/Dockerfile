# flexstate: the daemon (and every other command) in a container.
# Build from the repository root:  docker build -f docker/Dockerfile -t flexstate .
# Not run on the development machines (no Docker engine there); see README.
FROM python:3.11-slim

WORKDIR /app
COPY . /app

# What serving needs, with the compiled kernels: not the [dev] extra (test tools, a browser
# driver) and not an editable install.
RUN python3 -m venv .venv && .venv/bin/pip install --no-cache-dir '.[fast]'

ENV PATH="/app/.venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1

ENTRYPOINT ["flexstate"]
# Secure by default: a client of the router over mutual TLS with the daemon's role config
# (mount it: compose.yaml does). Without it the command says the file is missing; it never
# listens unauthenticated on the container's interfaces.
CMD ["serve", "--zenoh-config", "/keys/daemon.json5"]
