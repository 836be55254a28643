# Grafana datasource provisioning: the Prometheus of deploy/prometheus/prometheus.yml.
# Copy to /etc/grafana/provisioning/datasources/. The uid is what the dashboard's
# `datasource` variable selects by default.
apiVersion: 1
datasources:
  - name: dvla-prometheus
    uid: dvla-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus.example:9090
    isDefault: true
    jsonData:
      # The scrape interval of prometheus.yml: Grafana's $__rate_interval derives from it.
      timeInterval: 15s
