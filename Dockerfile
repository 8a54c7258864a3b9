# syntax=docker/dockerfile:1
# The CoilPilot console (docs/deploy.md): `coilpilot serve` as an unprivileged user, data in
# the /data volume, healthy when GET /api/v1/health answers. Built by docker-compose.yml.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# The console runs as this user; /data is its only writable place besides /tmp.
RUN groupadd --system --gid 10001 coilpilot \
    && useradd --system --uid 10001 --gid coilpilot --home-dir /home/coilpilot \
       --create-home --shell /usr/sbin/nologin coilpilot \
    && mkdir -p /data /etc/coilpilot \
    && chown coilpilot:coilpilot /data

# The source stays in /app and is installed in place (editable): the server finds its
# database migrations (/app/migrations) and the browser console (/app/web) beside its code.
WORKDIR /app
COPY . /app
RUN python -m venv "$VIRTUAL_ENV" \
    && pip install --upgrade pip \
    && pip install -e /app \
    && python -m compileall -q /app/control /app/server /app/sim /app/bench \
    && chmod 0755 /app/deploy/docker-entrypoint.sh \
    && coilpilot --help > /dev/null

ENV COILPILOT_DATA_DIR=/data \
    COILPILOT_HOST=0.0.0.0 \
    COILPILOT_PORT=8000 \
    MPLCONFIGDIR=/tmp/matplotlib \
    HOME=/home/coilpilot

VOLUME ["/data"]
EXPOSE 8000
USER coilpilot:coilpilot

HEALTHCHECK --interval=30s --timeout=5s --start-period=120s --retries=3 \
    CMD ["python", "/app/deploy/healthcheck.py"]

# The entrypoint refuses `coilpilot serve` without COILPILOT_ROBOT and COILPILOT_TRACKER.
ENTRYPOINT ["/app/deploy/docker-entrypoint.sh"]
CMD ["coilpilot", "serve"]
