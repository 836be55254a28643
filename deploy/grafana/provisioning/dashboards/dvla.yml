# Grafana dashboard provisioning: loads deploy/grafana/dashboards/*.json at start-up and
# rereads them every 30 s. Copy this file to /etc/grafana/provisioning/dashboards/ and
# the dashboards to the path below (or point `path` at this checkout's folder).
apiVersion: 1
providers:
  - name: dvla
    folder: decent-vla
    type: file
    disableDeletion: true
    # Provisioned dashboards are changed in git (tests/loopback/test_prometheus.py runs
    # every panel query), not in the UI.
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/dvla
      foldersFromFilesStructure: false
