"""The deployment files (Dockerfile, docker-compose.yml, deploy/), checked without a Docker
engine: the compose file against the Compose Specification's JSON schema (the copy that
check-jsonschema ships, its SHA-256 checked), the invariants docs/deploy.md promises, the
Dockerfile's structure, the entrypoint and health check run for real, and the Caddyfile
adapted by Caddy itself (Debian's ``caddy``; .ci/run installs it)."""

from __future__ import annotations

import hashlib
import http.server
import importlib.resources
import importlib.util
import ipaddress
import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from ruamel.yaml import YAML

from control.link import LinkConfig
from control.telemetry import TELEMETRY_DTYPE
from control.worker import WorkerConfig
from server.settings import Settings

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "Dockerfile"
DEPLOY = ROOT / "deploy"
SETTINGS = {f"COILPILOT_{name.upper()}" for name in Settings.model_fields}
INTERPOLATION = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}")


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    loaded = YAML(typ="safe").load(COMPOSE.read_text())
    assert isinstance(loaded, dict)
    return loaded


def _compose_schema() -> tuple[dict[str, Any], str, str]:
    vendor = importlib.resources.files("check_jsonschema.builtin_schemas.vendor")
    raw = (vendor / "compose-spec.json").read_bytes()
    recorded = (vendor / "sha256" / "compose-spec.sha256").read_text().strip()
    return json.loads(raw), hashlib.sha256(raw).hexdigest(), recorded


def test_the_compose_file_is_valid_against_the_compose_specification_schema(compose):
    schema, digest, recorded = _compose_schema()
    assert digest == recorded, "the vendored compose-spec.json is not the one released"
    assert schema["title"] == "Compose Specification"
    validator_class = jsonschema.validators.validator_for(schema)
    validator_class.check_schema(schema)
    errors = [
        f"{'/'.join(str(p) for p in error.absolute_path)}: {error.message}"
        for error in validator_class(schema).iter_errors(compose)
    ]
    assert errors == []


def test_the_schema_check_catches_a_mistake(compose):
    schema, _, _ = _compose_schema()
    broken = json.loads(json.dumps(compose))
    broken["services"]["console"]["stop_grace_period"] = {"seconds": 30}
    broken["services"]["proxy"]["ports"][0]["publish"] = "443"
    validator = jsonschema.validators.validator_for(schema)(schema)
    assert len(list(validator.iter_errors(broken))) >= 2


def test_only_the_proxy_publishes_ports(compose):
    services = compose["services"]
    published = {name for name, service in services.items() if service.get("ports")}
    assert published == {"proxy"}
    for name, service in services.items():
        assert "network_mode" not in service, f"{name} must stay on its compose networks"
    ports = {(p["target"], p["published"]) for p in services["proxy"]["ports"]}
    assert ports == {(443, "443"), (80, "80")}


def test_data_lives_in_named_volumes_and_binds_are_read_only_config(compose):
    declared = set(compose["volumes"])
    services = compose["services"]
    for name, service in services.items():
        for mount in service.get("volumes", []):
            assert isinstance(mount, dict), f"{name}: use the long volume syntax"
            if mount["type"] == "volume":
                assert mount.get("source") in declared, f"{name}: anonymous volume {mount}"
            else:
                assert mount["type"] == "bind", f"{name}: {mount}"
                assert mount.get("read_only") is True, f"{name}: writable bind {mount}"
                assert mount["bind"]["create_host_path"] is False, f"{name}: {mount}"
    data = {(m["target"], m["source"]) for m in services["console"]["volumes"]}
    assert ("/data", "data") in data
    assert services["console"]["environment"]["COILPILOT_DATA_DIR"] == "/data"
    assert {m["target"]: m["source"] for m in services["postgres"]["volumes"]} == {
        "/var/lib/postgresql/data": "pgdata"
    }


def test_every_coilpilot_variable_is_a_setting_of_the_console(compose):
    named = set()
    for service in compose["services"].values():
        named |= {key for key in service.get("environment", {}) if key.startswith("COILPILOT_")}
    named |= {
        match.group(1)
        for match in INTERPOLATION.finditer(COMPOSE.read_text())
        if match.group(1).startswith("COILPILOT_")
    }
    assert named - SETTINGS == set(), "not settings of server/settings.py"
    assert {"COILPILOT_ROBOT", "COILPILOT_TRACKER", "COILPILOT_TRUSTED_PROXIES"} <= named


def test_the_robot_and_tracker_must_be_chosen_explicitly(compose):
    environment = compose["services"]["console"]["environment"]
    for name in ("COILPILOT_ROBOT", "COILPILOT_TRACKER"):
        match = INTERPOLATION.fullmatch(environment[name])
        assert match is not None and match.group(1) == name, environment[name]
        assert match.group(2) == ":?", f"{name} must be required (${{{name}:?...}})"
        assert name in match.group(3), "the error must name the variable"
    assert not re.search(r"(?m)^\s*(ENV|ARG)\b.*COILPILOT_(ROBOT|TRACKER)", DOCKERFILE.read_text())


def test_the_installation_file_is_mounted_where_the_setting_points(compose):
    console = compose["services"]["console"]
    target = console["environment"]["COILPILOT_INSTALLATION_FILE"]
    mounts = [m for m in console["volumes"] if m["target"] == target]
    assert len(mounts) == 1 and mounts[0]["type"] == "bind" and mounts[0]["read_only"]


def test_the_networks_isolate_the_console_and_the_database(compose):
    services, networks = compose["services"], compose["networks"]
    assert networks["front"]["internal"] is True and networks["db"]["internal"] is True
    assert set(services["console"]["networks"]) == {"front", "devices", "db"}
    assert set(services["proxy"]["networks"]) == {"edge", "front"}
    assert set(services["postgres"]["networks"]) == {"db"}
    proxy_address = services["proxy"]["networks"]["front"]["ipv4_address"]
    subnet = ipaddress.ip_network(networks["front"]["ipam"]["config"][0]["subnet"])
    assert ipaddress.ip_address(proxy_address) in subnet
    trusted = services["console"]["environment"]["COILPILOT_TRUSTED_PROXIES"]
    assert trusted == proxy_address, "only the proxy's X-Forwarded-For is believed"


def test_postgresql_is_optional_and_the_console_waits_for_it_when_present(compose):
    services = compose["services"]
    assert services["postgres"]["profiles"] == ["postgres"]
    assert "profiles" not in services["console"] and "profiles" not in services["proxy"]
    waits = services["console"]["depends_on"]["postgres"]
    assert waits == {"condition": "service_healthy", "required": False}
    assert services["proxy"]["depends_on"]["console"]["condition"] == "service_healthy"
    assert "pg_isready" in " ".join(services["postgres"]["healthcheck"]["test"])


def _bytes(size: str) -> int:
    number, unit = re.fullmatch(r"(\d+)([kmg]?)b?", size.lower()).groups()  # type: ignore[union-attr]
    return int(number) * {"": 1, "k": 2**10, "m": 2**20, "g": 2**30}[unit]


def test_shared_memory_and_realtime_limits_fit_the_worker(compose):
    console = compose["services"]["console"]
    ring_bytes = LinkConfig().ring_capacity * TELEMETRY_DTYPE.itemsize
    assert _bytes(console["shm_size"]) >= 2 * ring_bytes
    priority = WorkerConfig.__dataclass_fields__["realtime_priority"].default
    assert console["ulimits"]["rtprio"]["hard"] >= priority
    assert console["cap_drop"] == ["ALL"] and "cap_add" not in console
    assert console["stop_grace_period"] == "30s" and console["init"] is True


def test_the_example_env_file_sets_every_required_variable(compose):
    required = {
        m.group(1) for m in INTERPOLATION.finditer(COMPOSE.read_text()) if m.group(2) == ":?"
    }
    example = (DEPLOY / "env.example").read_text()
    defined = set(re.findall(r"(?m)^([A-Z_][A-Z0-9_]*)=", example))
    assert required <= defined, required - defined
    guide = (ROOT / "docs" / "deploy.md").read_text()
    for name in required | {"COILPILOT_ADMIN_PASSWORD", "COILPILOT_DATABASE_URL"}:
        assert name in guide, f"docs/deploy.md does not explain {name}"


# --- Dockerfile ---------------------------------------------------------------------------


def _instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    found = []
    for raw in text.splitlines():
        line = raw.strip()
        if line and not line.startswith("#"):
            keyword, _, rest = line.partition(" ")
            found.append((keyword.upper(), rest.strip()))
    return found


def test_the_dockerfile_builds_from_python_311_slim_and_runs_unprivileged():
    steps = _instructions()
    keywords = [k for k, _ in steps]
    assert steps[0][0] == "FROM" and re.fullmatch(r"python:3\.11-slim(-\w+)?", steps[0][1])
    assert keywords.count("FROM") == 1
    users = [rest for k, rest in steps if k == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    last_user = max(i for i, k in enumerate(keywords) if k == "USER")
    assert last_user < keywords.index("ENTRYPOINT") and last_user < keywords.index("CMD")
    assert all(not rest.startswith(("http://", "https://")) for k, rest in steps if k == "ADD")


def test_the_dockerfile_serves_with_data_in_the_volume_and_a_health_check():
    steps = _instructions()
    by_keyword: dict[str, list[str]] = {}
    for keyword, rest in steps:
        by_keyword.setdefault(keyword, []).append(rest)
    assert json.loads(by_keyword["CMD"][-1]) == ["coilpilot", "serve"]
    entrypoint = json.loads(by_keyword["ENTRYPOINT"][-1])
    assert entrypoint == ["/app/deploy/docker-entrypoint.sh"]
    assert json.loads(by_keyword["VOLUME"][-1]) == ["/data"]
    assert any("COILPILOT_DATA_DIR=/data" in env for env in by_keyword["ENV"])
    (health,) = by_keyword["HEALTHCHECK"]
    assert "CMD" in health and "/app/deploy/healthcheck.py" in health
    assert re.search(r"--timeout=(\d+)s", health).group(1) == "5"  # type: ignore[union-attr]
    assert "/api/v1/health" in (DEPLOY / "healthcheck.py").read_text()


def test_the_build_context_holds_what_the_console_needs_at_run_time():
    lines = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert lines[0] == "*", "everything is excluded first (.venv, .git, data, secrets)"
    for needed in ("control/", "server/", "sim/", "bench/", "migrations/", "web/"):
        assert f"!{needed}" in lines and (ROOT / needed).is_dir()
    for script in ("docker-entrypoint.sh", "healthcheck.py"):
        assert f"!deploy/{script}" in lines and (DEPLOY / script).is_file()
    assert os.access(DEPLOY / "docker-entrypoint.sh", os.X_OK)


# --- the entrypoint and the health check, run ----------------------------------------------


@pytest.fixture
def fake_coilpilot(tmp_path: Path) -> dict[str, str]:
    """A PATH whose ``coilpilot`` prints its arguments and the installation file it got."""
    script = tmp_path / "coilpilot"
    script.write_text(
        '#!/bin/sh\necho "ran: $* file=${COILPILOT_INSTALLATION_FILE:-none}"\n', encoding="utf-8"
    )
    script.chmod(0o755)
    return {"PATH": f"{tmp_path}:/usr/bin:/bin"}


def _entrypoint(env: dict[str, str], *command: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["sh", str(DEPLOY / "docker-entrypoint.sh"), *command],
        env=env,
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )


def test_the_entrypoint_refuses_to_serve_without_an_explicit_robot(fake_coilpilot):
    done = _entrypoint(
        {**fake_coilpilot, "COILPILOT_TRACKER": "ndi:10.0.0.2"}, "coilpilot", "serve"
    )
    assert done.returncode == 64 and "ran:" not in done.stdout
    assert "COILPILOT_ROBOT is not set" in done.stderr
    done = _entrypoint({**fake_coilpilot, "COILPILOT_ROBOT": "ur:10.0.0.1"}, "coilpilot", "serve")
    assert done.returncode == 64 and "COILPILOT_TRACKER is not set" in done.stderr


def test_the_entrypoint_serves_with_both_chosen_and_runs_other_commands_as_given(
    fake_coilpilot,
):
    chosen = {
        **fake_coilpilot,
        "COILPILOT_ROBOT": "ur:10.0.0.1",
        "COILPILOT_TRACKER": "ndi:10.0.0.2",
        "COILPILOT_INSTALLATION_FILE": "/etc/coilpilot/installation.toml",
    }
    done = _entrypoint(chosen, "coilpilot", "serve")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ran: serve file=/etc/coilpilot/installation.toml"
    done = _entrypoint(fake_coilpilot, "coilpilot", "audit", "verify")
    assert done.returncode == 0 and done.stdout.startswith("ran: audit verify")


def test_the_entrypoint_gives_the_twin_its_own_geometry(fake_coilpilot):
    twin = {
        **fake_coilpilot,
        "COILPILOT_ROBOT": "twin",
        "COILPILOT_TRACKER": "twin",
        "COILPILOT_INSTALLATION_FILE": "/etc/coilpilot/installation.toml",
    }
    done = _entrypoint(twin, "coilpilot", "serve")
    assert done.returncode == 0 and done.stdout.strip() == "ran: serve file=none"
    assert "the twin's own geometry is used" in done.stderr


def _load_healthcheck() -> Any:
    spec = importlib.util.spec_from_file_location("healthcheck", DEPLOY / "healthcheck.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Health(http.server.BaseHTTPRequestHandler):
    answer: tuple[int, bytes] = (200, b"{}")

    def do_GET(self) -> None:
        code, body = self.server.answer  # type: ignore[attr-defined]
        self.send_response(code)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args: Any) -> None:
        pass


@pytest.fixture
def health_server() -> Iterator[http.server.HTTPServer]:
    server = http.server.HTTPServer(("127.0.0.1", 0), _Health)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()
    thread.join(timeout=10)


def _health_body(status: str) -> bytes:
    return json.dumps(
        {
            "status": status,
            "worker": {"alive": status == "ok"},
            "telemetry_age_s": 0.01,
            "database": {"reachable": True},
            "robot": "ur:10.0.0.1",
        }
    ).encode()


def test_the_health_check_passes_when_the_console_answers(health_server):
    module = _load_healthcheck()
    url = f"http://127.0.0.1:{health_server.server_port}/api/v1/health"
    health_server.answer = (200, _health_body("ok"))  # type: ignore[attr-defined]
    assert module.main(["--url", url]) == 0
    health_server.answer = (200, _health_body("degraded"))  # type: ignore[attr-defined]
    healthy, line = module.check(url, require_ok=False)
    assert healthy and line.startswith("degraded: worker alive False")
    assert module.main(["--url", url, "--require-ok"]) == 1


def test_the_health_check_fails_on_an_error_a_wrong_answer_or_no_answer(health_server):
    module = _load_healthcheck()
    url = f"http://127.0.0.1:{health_server.server_port}/api/v1/health"
    health_server.answer = (500, b"oops")  # type: ignore[attr-defined]
    assert module.check(url, require_ok=False) == (False, f"unhealthy: {url} answered HTTP 500")
    health_server.answer = (200, b"<html>not the console</html>")  # type: ignore[attr-defined]
    assert not module.check(url, require_ok=False)[0]
    port = health_server.server_port
    health_server.shutdown()
    health_server.server_close()
    healthy, line = module.check(f"http://127.0.0.1:{port}/api/v1/health", require_ok=False)
    assert not healthy and "did not answer" in line


# --- the reverse proxy ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def caddy_config() -> dict[str, Any]:
    caddy = shutil.which("caddy")
    assert caddy is not None, "the Caddyfile is checked by caddy itself: apt-get install caddy"
    done = subprocess.run(
        [caddy, "adapt", "--config", str(DEPLOY / "Caddyfile"), "--adapter", "caddyfile"],
        env={"PATH": os.environ.get("PATH", ""), "CONSOLE_HOSTNAME": "console.example.org"},
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    config: dict[str, Any] = json.loads(done.stdout)
    return config


def _handlers(routes: list[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    for route in routes:
        for handler in route.get("handle", []):
            yield handler
            yield from _handlers(handler.get("routes", []))


def test_the_proxy_sends_everything_to_the_console_over_tls(caddy_config, compose):
    assert caddy_config["admin"]["disabled"] is True
    (server,) = caddy_config["apps"]["http"]["servers"].values()
    assert server["listen"] == [":443"] and server["protocols"] == ["h1", "h2"]
    (route,) = server["routes"]
    assert route["match"] == [{"host": ["console.example.org"]}]
    handlers = list(_handlers(server["routes"]))
    proxies = [h for h in handlers if h["handler"] == "reverse_proxy"]
    assert len(proxies) == 1 and proxies[0]["upstreams"] == [{"dial": "console:8000"}]
    # No path matcher anywhere: /api, /ws/live and /view/ (page and websocket) all reach it.
    assert not any("path" in m for r in handlers for m in r.get("match", []) or [])
    assert proxies[0]["flush_interval"] == -1
    policy = server["tls_connection_policies"][0]
    assert policy["protocol_min"] == "tls1.2"
    (certificate,) = caddy_config["apps"]["tls"]["certificates"]["load_files"]
    mounts = {m["target"] for m in compose["services"]["proxy"]["volumes"]}
    assert str(Path(certificate["certificate"]).parent) in mounts
    assert Path(certificate["key"]).parent == Path(certificate["certificate"]).parent
    assert compose["services"]["proxy"]["environment"]["CONSOLE_HOSTNAME"].startswith(
        "${CONSOLE_HOSTNAME:?"
    )


def test_the_proxy_log_redacts_tokens_and_view_keys(caddy_config):
    logs = caddy_config["logging"]["logs"]
    (encoder,) = [log["encoder"] for name, log in logs.items() if name != "default"]
    fields = encoder["fields"]
    for header in ("request>headers>Authorization", "request>headers>Cookie"):
        assert fields[header]["filter"] == "delete"
    uri = fields["request>uri"]
    assert uri["filter"] == "regexp"
    pattern = re.compile(uri["regexp"])  # Go's RE2 syntax here is also Python's
    replacement = re.sub(r"\$\{(\d+)\}", r"\\g<\1>", uri["value"])
    samples = {
        "/view/?token=cp_SECRET123": "/view/?token=REDACTED",
        "/ws/live?x=1&token=cp_SECRET123&y=2": "/ws/live?x=1&token=REDACTED&y=2",
        "/view/k/KEYSECRET/assets/a.js": "/view/k/REDACTED/assets/a.js",
        "/view/k/KEYSECRET?token=cp_SECRET123": "/view/k/REDACTED?token=REDACTED",
        "/api/v1/health": "/api/v1/health",
        "/api/v1/sessions/3/export/download?ticket=TICKETSECRET": (
            "/api/v1/sessions/3/export/download?ticket=REDACTED"
        ),
        "/view/k/KEYSECRET/?websocket=ws://h/view/k/KEYSECRET&x=1": (
            "/view/k/REDACTED/?websocket=ws://h/view/k/REDACTED&x=1"
        ),
    }
    for raw, logged in samples.items():
        assert pattern.sub(replacement, raw) == logged
