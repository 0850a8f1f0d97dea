# Prometheus for the compose stack (docker-compose.yml): scrapes the API server's /metrics, which
# adds up the server's and every worker's counters (they share the /data volume's metrics folder).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: ladder
    metrics_path: /metrics
    # /metrics answers only with LADDER_METRICS_TOKEN (compose hands the same value to both).
    authorization:
      type: Bearer
      credentials_file: /etc/prometheus/metrics_token
    static_configs:
      - targets: ["api:8000"]
