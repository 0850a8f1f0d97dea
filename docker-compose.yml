# The scale-out shape (DESIGN.md §7): PostgreSQL, a one-shot migration, the API server and workers.
#
#   docker compose up --build --scale worker=4
#   docker compose run --rm api ladder users create --username admin --password ... --role admin
#
# Workers share the job queue in PostgreSQL (FOR UPDATE SKIP LOCKED) and the /data volume (frames,
# policies, datasets); scale them freely. On several machines, point DATABASE_URL at one
# PostgreSQL and mount one shared file system at /data.
#
# Monitoring: Prometheus (http://127.0.0.1:9090) scrapes the API's /metrics, which adds up the
# server's and every worker's counters (their files are in /data/metrics); Grafana
# (http://127.0.0.1:3000, admin / $GRAFANA_ADMIN_PASSWORD) shows deploy/grafana/dashboards/.
# /metrics wants LADDER_METRICS_TOKEN: set your own, the default below is public.

x-ladder: &ladder
  build: .
  image: ladder:latest
  environment: &ladder-env
    DATABASE_URL: postgresql+psycopg://ladder:${POSTGRES_PASSWORD:-ladder}@db:5432/ladder
    LADDER_DATA_DIR: /data
    LADDER_SECRET_KEY: ${LADDER_SECRET_KEY:-}
    LADDER_WORKER_LEASE_SECONDS: "60"
    LADDER_WORKER_TORCH_THREADS: "1"
  volumes:
    - ladder-data:/data

services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: ladder
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-ladder}
      POSTGRES_DB: ladder
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U ladder -d ladder"]
      interval: 2s
      timeout: 3s
      retries: 30

  migrate:
    <<: *ladder
    command: ["ladder", "migrate"]
    restart: "no"
    depends_on:
      db:
        condition: service_healthy

  api:
    <<: *ladder
    environment:
      <<: *ladder-env
      LADDER_METRICS_TOKEN: ${LADDER_METRICS_TOKEN:-ladder-metrics-change-me}
    command: ["ladder", "serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "${LADDER_PORT:-8000}:8000"
    restart: unless-stopped
    depends_on:
      migrate:
        condition: service_completed_successfully

  worker:
    <<: *ladder
    command: ["ladder", "worker"]
    restart: unless-stopped
    # SIGTERM lets the job in hand finish (or be released) before the container stops.
    stop_grace_period: 60s
    healthcheck:
      disable: true
    depends_on:
      migrate:
        condition: service_completed_successfully

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
    volumes:
      - ./deploy/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    configs:
      - source: metrics_token
        target: /etc/prometheus/metrics_token
    ports:
      - "127.0.0.1:${PROMETHEUS_PORT:-9090}:9090"  # no auth of its own: this host only
    restart: unless-stopped
    depends_on:
      - api

  grafana:
    image: grafana/grafana:12.1.0
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/grafana/dashboards/ladder.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "${GRAFANA_PORT:-3000}:3000"
    restart: unless-stopped
    depends_on:
      - prometheus

configs:
  # The scrape's bearer token, the same value the api service checks (inline `content`:
  # Docker Compose 2.23 or newer).
  metrics_token:
    content: ${LADDER_METRICS_TOKEN:-ladder-metrics-change-me}

volumes:
  pg-data:
  ladder-data:
  prometheus-data:
  grafana-data:
