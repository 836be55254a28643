# Prometheus configuration for one decent-vla federation: the aggregation server and its
# sites. Each daemon serves /metrics on its --metrics-listen address (the ready file's
# metrics_address); the hosts and ports below are examples to replace.
#
#   promtool check config deploy/prometheus/prometheus.yml
#   prometheus --config.file=deploy/prometheus/prometheus.yml
#
# Sites dial out to the server and may sit behind NAT: when Prometheus cannot reach a
# site's metrics port, run a Prometheus at the site and federate or remote-write it; the
# server's own metrics (active and selected sites, rejected updates) still cover every
# site from the server side.
global:
  # A round takes seconds to hours; 15 s resolves the shortest and keeps the TSDB small.
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    federation: dvla

rule_files:
  - alerts.yml

# alerting:
#   alertmanagers:
#     - static_configs:
#         - targets: ["alertmanager.example:9093"]

scrape_configs:
  - job_name: dvla-server
    static_configs:
      - targets: ["dvla-server.example:9100"]

  - job_name: dvla-client
    # One target per site. The `site` label names the site in the dashboard's per-site
    # panels (it must match the site's --site-id; sites do not label their own series).
    static_configs:
      - targets: ["site-0.example:9101"]
        labels:
          site: site-0
      - targets: ["site-1.example:9101"]
        labels:
          site: site-1
    # With many sites, list them in files instead, reread without a restart:
    # file_sd_configs:
    #   - files: ["/etc/prometheus/dvla-sites/*.yml"]
    # each file holding entries such as
    #   - targets: ["site-2.example:9101"]
    #     labels: {site: site-2}
