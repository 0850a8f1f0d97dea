# Grafana's data source for the compose stack: the Prometheus service.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: ladder-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
