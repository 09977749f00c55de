# flexstate: the daemon (and every other command) in a container.
# Build from the repository root:  docker build -f docker/Dockerfile -t flexstate .
# Not run on the development machines (no Docker engine there); see README.
FROM python:3.11-slim

WORKDIR /app
COPY . /app

# The same install commands as the README.
RUN python3 -m venv .venv && .venv/bin/pip install --no-cache-dir -e '.[dev]'

ENV PATH="/app/.venv/bin:${PATH}" \
    PYTHONUNBUFFERED=1

# 7447: the Zenoh endpoint when the daemon runs in peer mode and listens itself (compose.yaml
# runs it as a client of the router instead, with --zenoh-config).
EXPOSE 7447
ENTRYPOINT ["flexstate"]
CMD ["serve", "--listen", "tcp/0.0.0.0:7447"]
