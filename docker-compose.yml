# The RISO console on a lab machine: the server (simulator backend) and PostgreSQL 16.
#
#   RISO_ADMIN_TOKEN=$(openssl rand -hex 32) docker compose up -d
#
# docs/deployment.md covers backups, upgrades, the lab network and the hardware backend.
#
# Variables compose reads from the shell, or from a `.env` file beside this one (compose reads it
# itself; keep it mode 600 — every `docker compose` command needs RISO_ADMIN_TOKEN set):
#   RISO_ADMIN_TOKEN  required. The admin bearer token of the API and the dashboard.
#   RISO_DB_PASSWORD  the PostgreSQL password of the `riso` role; default `riso`. It is written
#                     into RISO_DATABASE_URL, so use URL-safe characters (openssl rand -hex 24).
#                     It takes effect only when the pgdata volume is first created.

services:
  server:
    build: .
    image: riso:latest
    restart: unless-stopped
    environment:
      # Where the server keeps its data. Alembic migrations run at every start.
      RISO_DATABASE_URL: postgresql+psycopg://riso:${RISO_DB_PASSWORD:-riso}@db:5432/riso
      # The admin token, compared in constant time. (Without compose, `riso serve` generates one
      # and saves it in RISO_DATA_DIR.)
      RISO_ADMIN_TOKEN: ${RISO_ADMIN_TOKEN:?set RISO_ADMIN_TOKEN}
      # The server's own files (admin token if generated, the station's lock file).
      RISO_DATA_DIR: /data
      # Samples wait here while PostgreSQL cannot take them: on its own volume, so that a full
      # data volume does not take the spool with it.
      RISO_SPOOL_DIR: /spool
      # This server's station (a rig or a simulator): one process per station; several stations
      # may share one PostgreSQL, each with its own name. Default: sim-<container host name>,
      # which changes with the container, so name it.
      RISO_STATION: ${RISO_STATION:-sim-1}
      # The 3D view's own origin, a second port of the server that the console and the
      # dashboard frame the view from (another origin renders in another browser process, so
      # the view cannot starve the console's input). The server writes this port into the
      # frame's address, so it is the same number inside the container and on the host.
      RISO_VIEW_PORT: ${RISO_HOST_VIEW_PORT:-8001}
      # Optional, shown with their defaults:
      # RISO_BACKEND: sim             # `hardware`: see docs/deployment.md
      # RISO_RIG: /data/rig.toml      # the rig file, needed by the hardware backend
      # RISO_LOOP_HZ: "100"           # control loop rate [Hz]
      # RISO_INPUT_TIMEOUT_S: "0.25"  # operator input older than this counts as no input [s]
      # RISO_MAX_BODY_BYTES: "1048576"  # larger request bodies get 413 before they are read
      # RISO_MAX_SOCKETS_PER_RUN: "8"   # operator sockets (tabs, viewers) one run may open
      # RISO_ALLOWED_ORIGINS: ""        # extra page origins the operator socket accepts, e.g.
      #                                 # "http://192.168.1.20:8000" behind a reverse proxy
      # Not to be set here: RISO_HOST (the image's command listens on 0.0.0.0 inside the
      # container), RISO_PORT (8000, published below), RISO_VISER_PORT and RISO_VISER_HOST
      # (viser's own process: on the container's loopback, reached only through the server,
      # which serves the view on its own ports, so nothing of it is published).
    ports:
      # Published on the host's loopback only. The host side comes from RISO_HOST_PORT and
      # RISO_HOST_VIEW_PORT (defaults 8000 and 8001), so the stack runs beside a `make run`:
      # `RISO_HOST_PORT=8100 RISO_HOST_VIEW_PORT=8101 docker compose up`. To serve the console
      # and dashboard to the lab network, publish both on the machine's lab address instead,
      # e.g. "192.168.1.20:${RISO_HOST_PORT:-8000}:8000" (docs/deployment.md).
      - "127.0.0.1:${RISO_HOST_PORT:-8000}:8000"
      # The 3D view's origin: published beside the console's port, on the same address.
      - "127.0.0.1:${RISO_HOST_VIEW_PORT:-8001}:${RISO_HOST_VIEW_PORT:-8001}"
    volumes:
      - riso-data:/data
      - riso-spool:/spool
    # `docker stop` sends SIGTERM: the server stops the arm, drains its queues (at most 5 s),
    # marks the run interrupted and exits 0, well inside this; only then would SIGKILL come.
    stop_grace_period: 20s
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4)"
      interval: 10s
      timeout: 5s
      retries: 3
      start_period: 60s

  db:
    image: postgres:16
    restart: unless-stopped
    environment:
      # The role, its password and the database the server connects to (RISO_DATABASE_URL).
      POSTGRES_USER: riso
      POSTGRES_PASSWORD: ${RISO_DB_PASSWORD:-riso}
      POSTGRES_DB: riso
    # No ports: only the server, on the compose network, reaches the database.
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      # Over TCP (-h 127.0.0.1): on a new volume the image's initialisation runs a temporary
      # server on the Unix socket only, which pg_isready without -h would report as ready.
      test: ["CMD", "pg_isready", "-h", "127.0.0.1", "-U", "riso", "-d", "riso"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 10s

volumes:
  # PostgreSQL's data: the studies, runs, trials and samples. Back it up (docs/deployment.md).
  pgdata:
  # The server's data directory (RISO_DATA_DIR).
  riso-data:
  # The sample spool (RISO_SPOOL_DIR), apart from the data directory.
  riso-spool:
