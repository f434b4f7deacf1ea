#!/usr/bin/env bash
# Brings up what the test suite needs beyond the Python environment: Debian's Chromium for the
# browser tests and a running PostgreSQL on 127.0.0.1:5432. Idempotent; safe on a machine that
# already has both.
set -euo pipefail

if ! command -v chromium >/dev/null 2>&1; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        echo "test-prereqs: installing Debian's chromium"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
    else
        echo "test-prereqs: chromium is missing; browser tests will be skipped" >&2
    fi
fi

pg_ready() { pg_isready -h 127.0.0.1 -p 5432 -q 2>/dev/null; }
if command -v pg_isready >/dev/null 2>&1 && ! pg_ready; then
    if command -v pg_ctlcluster >/dev/null 2>&1; then
        echo "test-prereqs: starting PostgreSQL"
        pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -1)" main start || true
        for _ in $(seq 1 30); do pg_ready && break; sleep 1; done
    fi
fi
if ! command -v pg_isready >/dev/null 2>&1 && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "test-prereqs: installing PostgreSQL"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
    pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql | head -1)" main start || true
    for _ in $(seq 1 30); do pg_ready && break; sleep 1; done
    su postgres -c "psql -c \"CREATE ROLE root SUPERUSER LOGIN\"" || true
    su postgres -c "createdb -O root test" || true
fi
