# The RISO console in one image: `riso serve` on the simulator backend (the base install).
# docker-compose.yml runs it beside PostgreSQL 16; docs/deployment.md is the lab's guide.
FROM python:3.11-slim

# Extras installed beside the base install, e.g. the rig's drivers:
#   docker compose build --build-arg RISO_EXTRAS=hardware
ARG RISO_EXTRAS=

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RISO_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/var/cache/riso/numba

WORKDIR /app
COPY . /app
# Installed in place (--editable): server/app.py and server/db/engine.py find web/ and migrations/ beside
# the packages in this source tree, and a plain `pip install .` copies only the packages into
# site-packages, so the server would start without its pages and fail to migrate. The bytecode is
# compiled here because the server's user cannot write to /app; so are the numba kernels
# (riso_control/_jit.py), into NUMBA_CACHE_DIR, so that the server does not compile them at
# every start.
# The versions are constraints.txt's, as `make install` installs them (the study's numbers depend
# on them to the last bit).
# The per-tick modules are compiled with mypyc (riso_control/_native.py): gcc and mypy are
# needed for that step only and leave the image with it.
RUN pip install --constraint=constraints.txt --editable ".${RISO_EXTRAS:+[${RISO_EXTRAS}]}" \
    && apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --constraint=constraints.txt "mypy>=2.0" \
    && python scripts/build_native.py --strict \
    && pip uninstall -y mypy \
    && apt-get purge -y --auto-remove gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/* build \
    && python -m compileall -q riso_control server studies migrations \
    && python -c "import riso_control.kinematics, riso_control.intent, riso_control._native as n; assert n.STATUS.compiled, n.STATUS.reason"

# The server runs unprivileged; /data is its own, and a new named volume mounted there takes the
# owner from the image.
RUN useradd --system --uid 10001 --user-group --create-home riso \
    && mkdir -p /data \
    && chown riso:riso /data \
    && chown -R riso:riso /var/cache/riso
USER riso
VOLUME /data

# 8000: console, dashboard and API. 8001: the 3D view's own origin (behind the same tokens).
# viser's own process listens on the container's loopback only: nothing of it is exposed.
EXPOSE 8000 8001

HEALTHCHECK --interval=10s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('RISO_PORT', '8000') + '/api/health', timeout=4)"]

# Inside the container 0.0.0.0 is needed for Docker's port publishing to reach the server;
# docker-compose.yml publishes the ports on the host's loopback only.
CMD ["riso", "serve", "--host", "0.0.0.0", "--allow-lan"]
