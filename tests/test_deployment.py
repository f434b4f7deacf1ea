"""The deployment files (docker-compose.yml, Dockerfile, .dockerignore) against the server.

No Docker engine is needed: the files are parsed, and each fact they state is checked against the
code it must match (``Settings``, the ``riso`` command line, the app's routes). Every check is one
that breaks ``docker compose up`` for a lab if it fails.
"""

from __future__ import annotations

import http.server
import json
import re
import shlex
import socket
import subprocess
import sys
import threading
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from server import app as server_app
from server.cli import build_parser
from server.config import Settings
from server.db import engine as server_db

REPO_ROOT = Path(__file__).resolve().parent.parent
COMPOSE_FILE = REPO_ROOT / "docker-compose.yml"
DOCKERFILE = REPO_ROOT / "Dockerfile"
DOCKERIGNORE = REPO_ROOT / ".dockerignore"

ENV_PREFIX = str(Settings.model_config.get("env_prefix", ""))
SETTINGS_ENV_NAMES = frozenset(f"{ENV_PREFIX}{name}".upper() for name in Settings.model_fields)
DEFAULT_PORT = int(Settings.model_fields["port"].default)
DEFAULT_VISER_PORT = int(Settings.model_fields["viser_port"].default)
DEFAULT_VIEW_PORT = int(Settings.model_fields["view_port"].default)

# Compose interpolation: ${NAME}, ${NAME:-default}, ${NAME-default}, ${NAME:?error}, ${NAME?error}.
INTERPOLATION = re.compile(r"\$\{(?P<name>\w+)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}")
RISO_NAME = re.compile(rf"\b{ENV_PREFIX}[A-Z0-9_]+\b")
# The shell a lab would run `docker compose up` from: only the required token is set.
HOST_ENV = {"RISO_ADMIN_TOKEN": "token-from-the-shell"}


def interpolate(value: str, host_env: Mapping[str, str]) -> str:
    """Substitutes ``${...}`` as docker compose does; a missing required variable raises."""

    def substitute(match: re.Match[str]) -> str:
        name, op, arg = match["name"], match["op"] or "", match["arg"] or ""
        value = host_env.get(name)
        unset = value is None or (op.startswith(":") and value == "")
        if not unset:
            return str(value)
        if op.endswith("?"):
            raise KeyError(f"{name}: {arg}")
        return arg if op.endswith("-") else ""

    return INTERPOLATION.sub(substitute, value)


def environment(service: Mapping[str, Any]) -> dict[str, str]:
    """A service's ``environment:``, in either of compose's two forms, as a dict of strings."""
    env = service.get("environment") or {}
    if isinstance(env, list):
        return dict(str(item).partition("=")[::2] for item in env)
    return {str(key): "" if value is None else str(value) for key, value in env.items()}


def published_ports(
    service: Mapping[str, Any], host_env: Mapping[str, str] = HOST_ENV
) -> list[tuple[str, int, int]]:
    """``(host_ip, host_port, container_port)`` of each short-syntax ``ports:`` entry, with the
    host shell's variables substituted as compose does."""
    ports = []
    for entry in service.get("ports", []):
        parts = interpolate(str(entry), host_env).removesuffix("/tcp").split(":")
        assert len(parts) == 3, f"{entry!r}: publish with an explicit host address"
        ports.append((parts[0], int(parts[1]), int(parts[2])))
    return ports


def healthcheck_command(service: Mapping[str, Any]) -> list[str]:
    test = service["healthcheck"]["test"]
    if isinstance(test, str):
        return shlex.split(test)
    assert test[0] in ("CMD", "CMD-SHELL"), test
    return [str(part) for part in test[1:]]


def dockerfile_instructions() -> list[tuple[str, str]]:
    """``(INSTRUCTION, arguments)`` pairs, continuation lines joined and comments dropped."""
    instructions: list[tuple[str, str]] = []
    pending = ""
    for line in DOCKERFILE.read_text(encoding="utf-8").splitlines():
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        keyword, _, arguments = (pending + stripped).partition(" ")
        instructions.append((keyword.upper(), arguments.strip()))
        pending = ""
    return instructions


def dockerfile_args(keyword: str) -> list[str]:
    return [arguments for key, arguments in dockerfile_instructions() if key == keyword]


def dockerfile_env() -> dict[str, str]:
    env: dict[str, str] = {}
    for arguments in dockerfile_args("ENV"):
        for pair in shlex.split(arguments):
            key, _, value = pair.partition("=")
            env[key] = value
    return env


def exec_form(arguments: str) -> list[str]:
    """The JSON array of an exec-form ``CMD`` (a shell-form string would not take signals)."""
    parsed = json.loads(arguments)
    assert isinstance(parsed, list), arguments
    return [str(part) for part in parsed]


def dockerfile_healthcheck() -> list[str]:
    (arguments,) = dockerfile_args("HEALTHCHECK")
    words = arguments.split(" ")
    start = words.index("CMD")
    assert all(word.startswith("--") for word in words[:start] if word), arguments
    return exec_form(" ".join(words[start + 1 :]))


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    loaded = yaml.safe_load(COMPOSE_FILE.read_text(encoding="utf-8"))
    assert isinstance(loaded, dict)
    return loaded


@pytest.fixture(scope="module")
def server(compose: dict[str, Any]) -> dict[str, Any]:
    return dict(compose["services"]["server"])


@pytest.fixture(scope="module")
def db(compose: dict[str, Any]) -> dict[str, Any]:
    return dict(compose["services"]["db"])


def test_compose_runs_the_server_built_here_and_postgres_16(compose: dict[str, Any]) -> None:
    # docs/deployment.md names both services (`docker compose exec db pg_dump ...`).
    assert set(compose["services"]) == {"server", "db"}
    build = compose["services"]["server"]["build"]
    assert (build if isinstance(build, str) else build.get("context", ".")) == "."
    assert str(compose["services"]["db"]["image"]).split(":") == ["postgres", "16"]


def test_every_riso_variable_in_compose_is_a_setting(server: dict[str, Any]) -> None:
    text = COMPOSE_FILE.read_text(encoding="utf-8")
    # Variables compose itself reads from the shell (e.g. RISO_DB_PASSWORD) are not the server's.
    host_only = {m["name"] for m in INTERPOLATION.finditer(text)} - set(environment(server))
    mentioned = set(RISO_NAME.findall(text)) - host_only
    assert mentioned <= SETTINGS_ENV_NAMES, (
        f"the server reads no {sorted(mentioned - SETTINGS_ENV_NAMES)}"
    )
    passed = {name for name in environment(server) if name.startswith(ENV_PREFIX)}
    assert passed <= SETTINGS_ENV_NAMES
    assert {"RISO_DATABASE_URL", "RISO_ADMIN_TOKEN", "RISO_DATA_DIR"} <= passed
    # Each of the server's variables is documented in the file, set or commented.
    assert set(RISO_NAME.findall(text)) >= SETTINGS_ENV_NAMES


def test_riso_serve_help_names_only_settings_and_the_main_ones(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from server.cli import SERVE_ENVIRONMENT

    named = set(RISO_NAME.findall(SERVE_ENVIRONMENT))
    assert named <= SETTINGS_ENV_NAMES, f"the server reads no {sorted(named - SETTINGS_ENV_NAMES)}"
    assert {"RISO_DATABASE_URL", "RISO_DATA_DIR", "RISO_ADMIN_TOKEN", "RISO_STATION"} <= named
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--help"])
    assert SERVE_ENVIRONMENT in capsys.readouterr().out


def test_admin_token_is_required_from_the_shell(server: dict[str, Any]) -> None:
    value = environment(server)["RISO_ADMIN_TOKEN"]
    match = INTERPOLATION.fullmatch(value)
    assert match is not None and match["name"] == "RISO_ADMIN_TOKEN"
    assert match["op"] == ":?", "compose must refuse to start without (or with an empty) token"
    assert interpolate(value, HOST_ENV) == HOST_ENV["RISO_ADMIN_TOKEN"]
    with pytest.raises(KeyError):
        interpolate(value, {"RISO_ADMIN_TOKEN": ""})


def test_published_ports_are_the_servers_ports_on_loopback(server: dict[str, Any]) -> None:
    env = environment(server)

    def view_port(host_env: Mapping[str, str]) -> int:
        return int(interpolate(env.get("RISO_VIEW_PORT", str(DEFAULT_VIEW_PORT)), host_env))

    expected = {int(env.get("RISO_PORT", DEFAULT_PORT)), view_port(HOST_ENV)}
    ports = published_ports(server)
    assert {container for _, _, container in ports} == expected == {8000, 8001}
    assert all(host == container for _, host, container in ports)
    # Loopback by default: opening to the lab network is a deliberate edit (docs/deployment.md).
    assert {ip for ip, _, _ in ports} == {"127.0.0.1"}
    # The host side moves with variables, so the stack can run beside a `make run`.
    moved_env = {**HOST_ENV, "RISO_HOST_PORT": "8100", "RISO_HOST_VIEW_PORT": "8101"}
    moved = published_ports(server, moved_env)
    assert sorted((host, container) for _, host, container in moved) == [(8100, 8000), (8101, 8101)]
    # The server writes the view's port into the console's frame address: the port it
    # listens on inside the container must be the one the host publishes.
    assert view_port(moved_env) == 8101
    exposed = {int(port) for arguments in dockerfile_args("EXPOSE") for port in arguments.split()}
    assert exposed == expected


def test_the_viser_process_stays_on_the_containers_loopback(server: dict[str, Any]) -> None:
    # The view reaches browsers through the server's own ports; viser's process has no login,
    # so it must neither bind the container's interfaces nor be published.
    env = environment(server)
    viser_host = env.get("RISO_VISER_HOST", str(Settings.model_fields["viser_host"].default))
    assert viser_host in ("127.0.0.1", "localhost", "::1"), viser_host
    viser_port = int(env.get("RISO_VISER_PORT", DEFAULT_VISER_PORT))
    assert viser_port not in {container for _, _, container in published_ports(server)}


@pytest.mark.parametrize(
    "host_env",
    [HOST_ENV, {**HOST_ENV, "RISO_DB_PASSWORD": "f00dcafe-1234"}],
    ids=["default-password", "password-from-the-shell"],
)
def test_database_url_reaches_the_db_service(
    server: dict[str, Any], db: dict[str, Any], host_env: dict[str, str]
) -> None:
    url = make_url(interpolate(environment(server)["RISO_DATABASE_URL"], host_env))
    db_env = {key: interpolate(value, host_env) for key, value in environment(db).items()}
    assert url.drivername == "postgresql+psycopg"
    assert (url.host, url.port or 5432) == ("db", 5432)
    assert url.username == db_env["POSTGRES_USER"]
    assert url.password == db_env["POSTGRES_PASSWORD"]
    assert url.database == db_env.get("POSTGRES_DB", db_env["POSTGRES_USER"])
    # The driver the URL names ships with the base install the image makes.
    url.get_dialect().import_dbapi()


def test_server_starts_once_the_database_is_healthy(server: dict[str, Any]) -> None:
    assert server["depends_on"]["db"]["condition"] == "service_healthy"


def test_both_services_have_healthchecks(server: dict[str, Any], db: dict[str, Any]) -> None:
    server_check = " ".join(healthcheck_command(server))
    env = environment(server)
    port = int(env.get("RISO_PORT", DEFAULT_PORT))
    assert f"http://127.0.0.1:{port}/api/health" in server_check
    db_check = healthcheck_command(db)
    db_env = environment(db)
    assert db_check[0] == "pg_isready"
    options = dict(zip(db_check[1::2], db_check[2::2], strict=True))
    assert options["-U"] == db_env["POSTGRES_USER"]
    assert options["-d"] == db_env["POSTGRES_DB"]
    # Over TCP: on a new volume the socket answers during initialisation, before TCP listens, and
    # the server would start against a database it cannot reach.
    assert options["-h"] == "127.0.0.1"


def test_named_volumes_are_declared_and_hold_the_data(
    compose: dict[str, Any], server: dict[str, Any], db: dict[str, Any]
) -> None:
    declared = set(compose.get("volumes") or {})

    def named_mounts(service: Mapping[str, Any]) -> dict[str, str]:
        mounts = {}
        for entry in service.get("volumes", []):
            source, _, target = str(entry).partition(":")
            if not source.startswith(("/", ".", "~")):
                mounts[target.split(":")[0]] = source
        return mounts

    server_mounts, db_mounts = named_mounts(server), named_mounts(db)
    assert set(server_mounts.values()) | set(db_mounts.values()) == declared
    assert "/var/lib/postgresql/data" in db_mounts
    # The server's data directory, as compose and the image set it, is the volume.
    data_dir = environment(server)["RISO_DATA_DIR"]
    assert data_dir in server_mounts
    assert dockerfile_env()["RISO_DATA_DIR"] == data_dir
    assert data_dir in {
        word for arguments in dockerfile_args("VOLUME") for word in arguments.split()
    }


class _Health(http.server.BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        self.send_response(200 if self.path == "/api/health" else 404)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def health_port() -> Iterator[int]:
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Health)
    thread = threading.Thread(target=httpd.serve_forever, daemon=True)
    thread.start()
    try:
        yield int(httpd.server_address[1])
    finally:
        httpd.shutdown()
        httpd.server_close()


def _closed_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def test_dockerfile_healthcheck_passes_only_when_the_server_answers(
    health_port: int, tmp_path: Path
) -> None:
    command = dockerfile_healthcheck()
    assert command[0] == "python"
    # The route, as the server's OpenAPI document publishes it.
    paths = server_app.create_app(Settings(data_dir=tmp_path)).openapi()["paths"]
    assert "/api/health" in command[-1] and "/api/health" in paths

    def run(port: int) -> int:
        env = {"RISO_PORT": str(port), "PATH": "/usr/bin:/bin"}
        return subprocess.run([sys.executable, *command[1:]], env=env, timeout=30).returncode

    assert run(health_port) == 0
    assert run(_closed_port()) != 0


def test_dockerfile_cmd_runs_riso_serve_on_all_interfaces() -> None:
    (arguments,) = dockerfile_args("CMD")
    command = exec_form(arguments)
    pyproject = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert command[0] in pyproject["project"]["scripts"]
    args = build_parser().parse_args(command[1:])
    assert args.command == "serve"
    # 0.0.0.0 inside the container, so that published ports reach it; serve refuses a
    # non-loopback host without --allow-lan.
    assert args.host == "0.0.0.0"
    assert args.allow_lan is True
    assert args.port in (None, DEFAULT_PORT)
    assert args.viser_port in (None, DEFAULT_VISER_PORT)
    assert args.view_port in (None, DEFAULT_VIEW_PORT)


def test_dockerfile_installs_the_project_from_the_repo() -> None:
    (base,) = dockerfile_args("FROM")
    assert base == "python:3.11-slim"
    (workdir,) = dockerfile_args("WORKDIR")
    copies = [shlex.split(arguments) for arguments in dockerfile_args("COPY")]
    assert [".", workdir] in copies or [".", "."] in copies
    installs = [
        shlex.split(arguments) for arguments in dockerfile_args("RUN") if "pip install" in arguments
    ]
    assert len(installs) == 1
    words = installs[0]
    pip_args = words[words.index("install") + 1 : words.index("&&") if "&&" in words else None]
    targets = [word for word in pip_args if not word.startswith("-")]
    assert len(targets) == 1 and targets[0].startswith(".")
    # The server finds web/ and migrations/ beside its packages, not inside them, so only an
    # in-place install keeps the pages and the migrations that run at start.
    if (
        REPO_ROOT / "web" == server_app.WEB_DIR
        or REPO_ROOT / "migrations" == server_db.MIGRATIONS_DIR
    ):
        assert "--editable" in pip_args or "-e" in pip_args
    (user,) = dockerfile_args("USER")
    assert user not in ("root", "0")


@pytest.mark.parametrize(("extras", "expected"), [("", "."), ("hardware", ".[hardware]")])
def test_the_hardware_build_arg_selects_the_extra(extras: str, expected: str) -> None:
    assert any(arguments.split("=")[0] == "RISO_EXTRAS" for arguments in dockerfile_args("ARG"))
    (run,) = [arguments for arguments in dockerfile_args("RUN") if "pip install" in arguments]
    words = shlex.split(run)
    (target,) = [word for word in words[words.index("install") + 1 :] if word.startswith(".")]
    # As the image's /bin/sh expands it, with the build argument given or not.
    shell = subprocess.run(
        ["sh", "-c", f'printf %s "{target}"'],
        env={"RISO_EXTRAS": extras},
        capture_output=True,
        text=True,
        check=True,
    )
    assert shell.stdout == expected
    pyproject = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    assert "hardware" in pyproject["project"]["optional-dependencies"]


def _dockerignore_patterns() -> list[re.Pattern[str]]:
    """The patterns as Docker reads them: anchored at the context's root, ``**`` for any depth."""
    patterns = []
    for line in DOCKERIGNORE.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        assert not line.startswith("!"), "this check does not model exceptions"
        parts = []
        for piece in re.split(r"(\*\*/?|\*|\?)", line.strip("/")):
            if piece.startswith("**"):
                parts.append("(?:.*/)?" if piece.endswith("/") else ".*")
            elif piece == "*":
                parts.append("[^/]*")
            elif piece == "?":
                parts.append("[^/]")
            else:
                parts.append(re.escape(piece))
        patterns.append(re.compile("".join(parts)))
    return patterns


def _ignored(path: str, patterns: list[re.Pattern[str]]) -> bool:
    """Whether Docker leaves ``path`` (relative, with /) out: it or a folder above it matches."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    return any(p.fullmatch(prefix) for p in patterns for prefix in prefixes)


def test_dockerignore_keeps_what_the_image_needs_and_no_secrets() -> None:
    patterns = _dockerignore_patterns()
    needed = ["pyproject.toml", "README.md", "riso_control", "server", "studies", "web"]
    needed.append("migrations")
    for name in needed:
        top = REPO_ROOT / name
        assert top.exists()
        files = [top] if top.is_file() else [p for p in top.rglob("*") if p.is_file()]
        for path in files:
            relative = path.relative_to(REPO_ROOT).as_posix()
            if "__pycache__" in relative or relative.endswith(".pyc"):
                continue
            # The host's compiled modules (riso_control/_native.py): the image builds its own.
            if relative.endswith(".so") or relative == "riso_control/_native_build.json":
                assert _ignored(relative, patterns), f".dockerignore lets {relative} in"
                continue
            assert not _ignored(relative, patterns), f".dockerignore drops {relative}"
    # The compose .env holds the admin token; the local venv would shadow the image's install.
    for name in (".env", ".venv", ".git"):
        assert _ignored(name, patterns), f".dockerignore lets {name} into the image"


def _pins() -> dict[str, str]:
    """constraints.txt as {normalised name: version}; every line a comment or ``name==version``."""
    pins = {}
    for line in (REPO_ROOT / "constraints.txt").read_text(encoding="utf-8").splitlines():
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep and version and not re.search(r"[<>=!~;@ ]", name + version), line
        pins[re.sub(r"[-_.]+", "-", name).lower()] = version
    return pins


def test_every_dependency_is_pinned_and_both_installs_use_the_pins() -> None:
    pyproject = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    project = pyproject["project"]
    requirements = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        requirements += [r for r in extra if not r.startswith("riso[")]
    # panda-python cannot share an environment with franky (pyproject.toml): it is not in the
    # development install, so it has no pin.
    names = {
        re.sub(r"[-_.]+", "-", re.split(r"[\[<>=!~; ]", r, maxsplit=1)[0]).lower()
        for r in requirements
    } - {"panda-python"}
    pins = _pins()
    assert names <= pins.keys(), sorted(names - pins.keys())
    # The numerics the golden study depends on to the last bit, by name.
    assert {"numpy", "numba", "llvmlite", "scipy", "mypy"} <= pins.keys()
    makefile = (REPO_ROOT / "Makefile").read_text(encoding="utf-8")
    assert "pip install --quiet --constraint=constraints.txt -e '.[dev]'" in makefile
    (run,) = [arguments for arguments in dockerfile_args("RUN") if "pip install" in arguments]
    installs = run.split("pip install")[1:]
    assert installs and all("--constraint=constraints.txt" in i.split("&&")[0] for i in installs)
    assert not _ignored("constraints.txt", _dockerignore_patterns())
