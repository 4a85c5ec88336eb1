# A station's daemon with a PostgreSQL database: `cp .env.example .env; docker compose up -d`.
#   postgres  the database (named volume mocapbench-db), published on the host's loopback only
#   migrate   one shot: `mocapbench db upgrade`, then exits; the daemon waits for it
#   daemon    `mocapbench serve`: the HTTP API on MOCAPBENCH_HOST:MOCAPBENCH_PORT, recordings and
#             the API token in the named volume mocapbench-data (the token is printed once in
#             `docker compose logs daemon` on the first start)
# The daemon runs with the host's network (network_mode: host): mocap systems stream over UDP
# multicast (NatNet, DTrack), which does not cross Docker's bridge network, and treadmills sit
# on the lab network. It therefore reaches PostgreSQL on 127.0.0.1 as well. Host networking
# needs a Linux host.
x-mocapbench: &mocapbench
  build: .
  image: mocapbench:latest
  network_mode: host
  environment:
    MOCAPBENCH_STORAGE__URL: postgresql+psycopg://${POSTGRES_USER:-mocapbench}:${POSTGRES_PASSWORD:-mocapbench}@127.0.0.1:${POSTGRES_PORT:-5432}/${POSTGRES_DB:-mocapbench}
    MOCAPBENCH_DATA_DIR: /data
    MOCAPBENCH_LOG_LEVEL: ${MOCAPBENCH_LOG_LEVEL:-INFO}

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: ${POSTGRES_USER:-mocapbench}
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-mocapbench}
      POSTGRES_DB: ${POSTGRES_DB:-mocapbench}
    ports:
      - "127.0.0.1:${POSTGRES_PORT:-5432}:5432"
    volumes:
      - mocapbench-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d $${POSTGRES_DB}"]
      interval: 5s
      timeout: 3s
      retries: 12
    restart: unless-stopped

  migrate:
    <<: *mocapbench
    command: ["db", "upgrade"]
    restart: "no"
    depends_on:
      postgres:
        condition: service_healthy

  daemon:
    <<: *mocapbench
    command:
      - "--config"
      - "/etc/mocapbench/lab.toml"
      - "serve"
      - "--host"
      - "${MOCAPBENCH_HOST:-127.0.0.1}"
      - "--port"
      - "${MOCAPBENCH_PORT:-8765}"
    volumes:
      - mocapbench-data:/data
      - ${MOCAPBENCH_LAB:-./config/labs/optitrack-modbus.toml}:/etc/mocapbench/lab.toml:ro
    depends_on:
      postgres:
        condition: service_healthy
      migrate:
        condition: service_completed_successfully
    healthcheck:
      test:
        - "CMD"
        - "python"
        - "-c"
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:${MOCAPBENCH_PORT:-8765}/api/v1/health', timeout=3).status != 200)"
      interval: 10s
      timeout: 5s
      start_period: 20s
      retries: 3
    # SIGTERM aborts an active session (belt stopped) and closes its recordings: give it time
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  mocapbench-db:
  mocapbench-data:
