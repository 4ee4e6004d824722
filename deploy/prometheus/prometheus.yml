# A scrape job for the bloodscan server, to merge into /etc/prometheus/prometheus.yml.
rule_files:
  - /etc/prometheus/bloodscan-alerts.yml   # deploy/prometheus/alerts.yml

scrape_configs:
  - job_name: bloodscan
    scrape_interval: 30s
    metrics_path: /metrics
    # With `metrics_token` set in server.toml:
    # authorization:
    #   credentials_file: /etc/prometheus/bloodscan-metrics-token
    static_configs:
      - targets: ["127.0.0.1:8080"]
