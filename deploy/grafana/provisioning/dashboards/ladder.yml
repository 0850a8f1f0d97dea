# Loads deploy/grafana/dashboards/*.json (mounted at /etc/grafana/dashboards) into Grafana.
apiVersion: 1
providers:
  - name: ladder
    folder: Ladder
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards
