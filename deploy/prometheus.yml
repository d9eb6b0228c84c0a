# Prometheus scrape config for tandem runs. Every process writes its endpoint as a file-based
# service-discovery target, runs/prometheus/<run>.<process>.json (labels: process, run; the folder
# is [telemetry] prometheus_targets), and removes it when it exits: this config scrapes every
# running process of every run. From the repository root:
#
#   prometheus --config.file=deploy/prometheus.yml
#
# then import deploy/grafana/tandem.json into Grafana with this Prometheus as its data source.
global:
  scrape_interval: 5s
  evaluation_interval: 5s
scrape_configs:
  - job_name: tandem
    file_sd_configs:
      # Relative to this file's folder.
      - files: ["../runs/prometheus/*.json"]
        refresh_interval: 10s
