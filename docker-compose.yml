# CoilPilot for a hospital: the console, a TLS reverse proxy in front of it, and optionally
# PostgreSQL (profile "postgres"). Step by step: docs/deploy.md.
#
#   cp deploy/env.example .env          # then edit: robot, tracker, host name, ...
#   docker compose up -d --build        # SQLite in the data volume
#   docker compose --profile postgres up -d --build   # with PostgreSQL (set the URL in .env)
#
# Only the proxy publishes ports (443, and 80 for the redirect to https). The console listens
# on the internal "front" network only; the 3D view (viser) and the controller worker stay on
# the console container's loopback. Data lives in named volumes.

name: coilpilot

services:
  console:
    build: .
    image: coilpilot-console:0.1.0
    init: true
    restart: unless-stopped
    # The worker makes the robot safe on SIGTERM before the console exits: give it time.
    stop_grace_period: 30s
    environment:
      # Chosen explicitly, never defaulted: compose refuses to start without them.
      COILPILOT_ROBOT: ${COILPILOT_ROBOT:?set COILPILOT_ROBOT in .env (ur:<robot address>, or twin for a training console)}
      COILPILOT_TRACKER: ${COILPILOT_TRACKER:?set COILPILOT_TRACKER in .env (ndi:<address>, openigtlink:<address>:<port>, or twin)}
      COILPILOT_INSTALLATION_FILE: /etc/coilpilot/installation.toml
      COILPILOT_DATA_DIR: /data
      COILPILOT_HOST: 0.0.0.0
      COILPILOT_PORT: "8000"
      # Empty: SQLite in /data. PostgreSQL: postgresql+psycopg://coilpilot:<password>@postgres:5432/coilpilot
      COILPILOT_DATABASE_URL: ${COILPILOT_DATABASE_URL:-}
      # Only for the first start (no user yet); empty: a password is generated and logged once.
      COILPILOT_ADMIN_PASSWORD: ${COILPILOT_ADMIN_PASSWORD:-}
      # The proxy's fixed address on "front": the only peer whose X-Forwarded-For is believed.
      COILPILOT_TRUSTED_PROXIES: 172.30.250.2
    volumes:
      - type: volume
        source: data
        target: /data
      - type: bind
        source: ${SITE_DIR:-./site}/installation.toml
        target: /etc/coilpilot/installation.toml
        read_only: true
        bind:
          create_host_path: false
    # The telemetry ring (~57 MB) lives in /dev/shm; Docker's default is 64 MB.
    shm_size: 256m
    # The controller worker asks for SCHED_FIFO priority 10 (control/worker.py): allowed to
    # the container's unprivileged user by this limit, without any capability.
    ulimits:
      rtprio:
        soft: 10
        hard: 10
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    networks:
      - front
      - devices
      - db
    depends_on:
      postgres:
        condition: service_healthy
        required: false

  proxy:
    image: caddy:2.8
    restart: unless-stopped
    environment:
      CONSOLE_HOSTNAME: ${CONSOLE_HOSTNAME:?set CONSOLE_HOSTNAME in .env (the name in the TLS certificate)}
    ports:
      - target: 443
        published: "443"
        protocol: tcp
        mode: host
      - target: 80
        published: "80"
        protocol: tcp
        mode: host
    volumes:
      - type: bind
        source: ./deploy/Caddyfile
        target: /etc/caddy/Caddyfile
        read_only: true
        bind:
          create_host_path: false
      - type: bind
        source: ${TLS_CERT_DIR:-./site/tls}
        target: /etc/caddy/certs
        read_only: true
        bind:
          create_host_path: false
      - type: volume
        source: proxy-data
        target: /data
      - type: volume
        source: proxy-config
        target: /config
    cap_drop:
      - ALL
    cap_add:
      - NET_BIND_SERVICE
    security_opt:
      - no-new-privileges:true
    networks:
      edge: {}
      front:
        ipv4_address: 172.30.250.2
    depends_on:
      console:
        condition: service_healthy

  postgres:
    image: postgres:16
    profiles:
      - postgres
    restart: unless-stopped
    environment:
      POSTGRES_USER: coilpilot
      POSTGRES_DB: coilpilot
      # The same password as in COILPILOT_DATABASE_URL. Needed on the first start only (it
      # initializes the volume); the server refuses to initialize without one.
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-}
    volumes:
      - type: volume
        source: pgdata
        target: /var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U coilpilot -d coilpilot"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s
    security_opt:
      - no-new-privileges:true
    networks:
      - db

networks:
  # The proxy's side: the only network with published ports.
  edge: {}
  # Proxy <-> console, nothing else; no way out.
  front:
    internal: true
    ipam:
      config:
        - subnet: 172.30.250.0/29
  # Console -> robot controller (RTDE 30004, dashboard 29999, script 30003) and tracker
  # (NDI 8765, OpenIGTLink 18944) on the robot LAN, through the host's routing.
  devices: {}
  # Console <-> PostgreSQL; no way out.
  db:
    internal: true

volumes:
  data: {}
  pgdata: {}
  proxy-data: {}
  proxy-config: {}
