# A scrape job for the bloodscan server, to merge into /etc/prometheus/prometheus.yml.
# Rule files are found relative to this file: install alerts.yml beside it (in
# /etc/prometheus/ with the merged prometheus.yml). `promtool check config` checks both.
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: bloodscan
    scrape_interval: 30s
    metrics_path: /metrics
    # With `metrics_token` set in server.toml:
    # authorization:
    #   credentials_file: /etc/prometheus/bloodscan-metrics-token
    static_configs:
      - targets: ["127.0.0.1:8080"]
