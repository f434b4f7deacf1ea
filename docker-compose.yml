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
      # The server's own files: the spool that keeps samples while PostgreSQL is unreachable.
      RISO_DATA_DIR: /data
      # The 3D view binds to the container's interfaces so that the published port reaches it;
      # the host publishes it on loopback only (below), because it has no login of its own.
      RISO_VISER_HOST: 0.0.0.0
      # Optional, shown with their defaults:
      # RISO_BACKEND: sim             # `hardware`: see docs/deployment.md
      # RISO_RIG: /data/rig.toml      # the rig file, needed by the hardware backend
      # RISO_LOOP_HZ: "100"           # control loop rate [Hz]
      # RISO_INPUT_TIMEOUT_S: "0.25"  # operator input older than this counts as no input [s]
      # Not to be set here: RISO_HOST (the image's command listens on 0.0.0.0 inside the
      # container), RISO_PORT and RISO_VISER_PORT (8000 and 8080, the ports published below).
    ports:
      # Published on the host's loopback only. To serve the console and dashboard to the lab
      # network, publish on the machine's lab address instead, e.g. "192.168.1.20:8000:8000"
      # (or "8000:8000" for every interface). Keep 8080 on loopback: the 3D view has no login.
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8080:8080"
    volumes:
      - riso-data:/data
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
