"""docker/compose.yaml and docker/Dockerfile, read as text (no Docker engine here): each
container mounts its own role's configuration only, read-only; ``ca.key`` reaches no
container; the image installs no [dev] extra and its default command listens on nothing
unauthenticated. And the role configurations themselves hold no CA key."""

from __future__ import annotations

import base64
import re
from pathlib import Path

from flexstate_service.security import ROLES, write_deployment

DOCKER = Path(__file__).resolve().parents[2] / "docker"


def compose_services(text: str) -> dict[str, dict[str, list[str] | str]]:
    """The services of a compose file in the block style this one is written in: per service
    its ``volumes`` (list items) and its ``command``/``entrypoint`` (the raw text after the key
    and any list items under it). Enough to read what each container mounts."""
    services: dict[str, dict[str, list[str] | str]] = {}
    current: dict[str, list[str] | str] | None = None
    key = None
    in_services = False
    for raw in text.splitlines():
        line = raw.split(" #", 1)[0].rstrip() if not raw.lstrip().startswith("#") else ""
        if not line:
            continue
        indent = len(line) - len(line.lstrip())
        body = line.strip()
        if indent == 0:
            in_services, current = body == "services:", None
        elif in_services and indent == 2 and body.endswith(":"):
            current = services[body[:-1]] = {}
        elif current is not None and indent == 4:
            key, _, value = body.partition(":")
            current[key] = [] if key == "volumes" else value.strip()
        elif current is not None and indent >= 6 and key is not None:
            item = body[2:].strip() if body.startswith("- ") else body
            if key == "volumes":
                current[key].append(item)    # type: ignore[union-attr]
            else:
                current[key] = f"{current[key]} {item}".strip()
    return services


def test_each_container_mounts_its_own_roles_config_only_read_only() -> None:
    services = compose_services((DOCKER / "compose.yaml").read_text())
    assert set(services) == {"router", "daemon", "replay"}
    own = {"router": "router.json5", "daemon": "daemon.json5", "replay": "replay.json5"}
    for name, svc in services.items():
        keys = [v for v in svc["volumes"] if v.startswith("./keys")]
        assert keys == [f"./keys/{own[name]}:/keys/{own[name]}:ro"], (name, svc["volumes"])
        others = [f for f in (f"{r}.{ext}" for r in ROLES for ext in ("key", "json5", "pem")) if f != own[name]]
        assert not any(o in v for v in svc["volumes"] for o in [*others, "ca.key"]), name
        # The command names the file it was given.
        assert f"/keys/{own[name]}" in f"{svc.get('command', '')} {svc.get('entrypoint', '')}", name


def test_the_compose_parser_reads_what_it_is_for() -> None:
    text = "services:\n  a:\n    image: x\n    volumes:\n      - ./k:/k:ro  # c\n      - ./o:/o\n    command: [\"s\"]\n"
    assert compose_services(text) == {"a": {"image": "x", "volumes": ["./k:/k:ro", "./o:/o"], "command": '["s"]'}}


def test_the_image_serves_without_dev_tools_and_its_default_is_secure() -> None:
    text = (DOCKER / "Dockerfile").read_text()
    code = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("#"))
    install = re.search(r"pip install[^\n]*", code)
    assert install and "[dev]" not in install[0] and " -e " not in install[0], install
    cmd = re.search(r"^CMD (.*)$", code, re.M)
    assert cmd and "0.0.0.0" not in cmd[1] and "--zenoh-config" in cmd[1] and "/keys/daemon.json5" in cmd[1]
    assert "0.0.0.0" not in code and "EXPOSE" not in code
    assert "docker/keys" in (DOCKER / "Dockerfile.dockerignore").read_text().split()


def test_no_role_config_holds_the_ca_key(tmp_path: Path) -> None:
    write_deployment(tmp_path / "k", "tls/router:7447")
    ca_key = (tmp_path / "k" / "ca.key").read_bytes()
    secret = base64.b64encode(ca_key).decode()
    for role in ROLES:
        text = (tmp_path / "k" / f"{role}.json5").read_text()
        assert secret not in text and "PRIVATE KEY" not in text.replace(base64.b64encode(
            (tmp_path / "k" / f"{role}.key").read_bytes()).decode(), ""), role
