# Prometheus scrape config for tandem runs. Every process writes its endpoint as a file-based
# service-discovery target, <run_dir>/metrics-<process>.targets.json (labels: process, run), next
# to its .addr file; this config scrapes every process of every run under runs/ (runs that ended
# show as down). From the repository root:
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
      - files: ["../runs/*/metrics-*.targets.json"]
        refresh_interval: 10s
