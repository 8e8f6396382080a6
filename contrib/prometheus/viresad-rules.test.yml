# Unit tests of viresad-rules.yml: `promtool test rules viresad-rules.test.yml`.
# Every alert has input series that fire it and series that must not (run by
# tests/unit/test_contrib.py). Scrapes every 15 s; `a+bxN` is a, a+b, ..., N+1 samples.
rule_files:
  - viresad-rules.yml

evaluation_interval: 15s

tests:
  # h1 goes down at 45 s; h2 stays up. The job is there, so nothing is absent.
  - interval: 15s
    input_series:
      - series: 'up{job="viresad", instance="h1:9717"}'
        values: "1 1 1 0x20"
      - series: 'up{job="viresad", instance="h2:9717"}'
        values: "1x23"
    alert_rule_test:
      - alertname: ViresadDown
        eval_time: 1m  # down for 15 s only: pending
        exp_alerts: []
      - alertname: ViresadDown
        eval_time: 3m
        exp_alerts:
          - exp_labels: {severity: critical, job: viresad, instance: "h1:9717"}
            exp_annotations:
              summary: "viresad on h1:9717 is down: /metrics cannot be scraped"
              runbook_url: "docs/operating.md#viresaddown"
      - alertname: ViresadMetricsAbsent
        eval_time: 5m
        exp_alerts: []

  # No viresad target at all (only another job's).
  - interval: 15s
    input_series:
      - series: 'up{job="node", instance="h1:9100"}'
        values: "1x40"
    alert_rule_test:
      - alertname: ViresadMetricsAbsent
        eval_time: 2m  # absent for 2 minutes only: pending
        exp_alerts: []
      - alertname: ViresadMetricsAbsent
        eval_time: 6m
        exp_alerts:
          - exp_labels: {severity: critical, job: viresad}
            exp_annotations:
              summary: "No viresad target is scraped (job viresad)"
              runbook_url: "docs/operating.md#viresadmetricsabsent"

  # The gauge holds the Unix time of the last step; the threshold is 3 of each daemon's
  # own intervals (viresad_interval_seconds). h1 (5 s) steps all along (value = scrape time);
  # h2's loop (5 s) stops after 60 s (value stuck at 60); h3 (5 s) lags 10 s, 2 intervals,
  # under the threshold; h5 lags the same 10 s at a 2-s interval, 5 intervals: fires; h6
  # (60 s) steps once a minute, its last step up to 45 s old, under its 180 s.
  - interval: 15s
    input_series:
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h1:9717"}'
        values: "0+15x20"
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h2:9717"}'
        values: "0+15x4 60x16"
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h3:9717"}'
        values: "0 5+15x19"
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h5:9717"}'
        values: "0 5+15x19"
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h6:9717"}'
        values: "0x3 60x3 120x3 180x3 240x3"
      - series: 'viresad_interval_seconds{job="viresad", instance="h1:9717"}'
        values: "5x20"
      - series: 'viresad_interval_seconds{job="viresad", instance="h2:9717"}'
        values: "5x20"
      - series: 'viresad_interval_seconds{job="viresad", instance="h3:9717"}'
        values: "5x20"
      - series: 'viresad_interval_seconds{job="viresad", instance="h5:9717"}'
        values: "2x20"
      - series: 'viresad_interval_seconds{job="viresad", instance="h6:9717"}'
        values: "60x20"
    alert_rule_test:
      - alertname: ViresadNoControlStep
        eval_time: 1m  # h5 lagging since 15 s: pending
        exp_alerts: []
      - alertname: ViresadNoControlStep
        eval_time: 2m  # h2 stale since 90 s: pending
        exp_alerts:
          - exp_labels: {severity: critical, job: viresad, instance: "h5:9717"}
            exp_annotations:
              summary: "viresad on h5:9717 has completed no control step for more than 3 intervals"
              runbook_url: "docs/operating.md#viresadnocontrolstep"
      - alertname: ViresadNoControlStep
        eval_time: 4m
        exp_alerts:
          - exp_labels: {severity: critical, job: viresad, instance: "h2:9717"}
            exp_annotations:
              summary: "viresad on h2:9717 has completed no control step for more than 3 intervals"
              runbook_url: "docs/operating.md#viresadnocontrolstep"
          - exp_labels: {severity: critical, job: viresad, instance: "h5:9717"}
            exp_annotations:
              summary: "viresad on h5:9717 has completed no control step for more than 3 intervals"
              runbook_url: "docs/operating.md#viresadnocontrolstep"

  # Scraped every 2 minutes, h4's last step is up to 105 s old at evaluation time, but never
  # older than 15 s at its own scrape: healthy.
  - interval: 2m
    input_series:
      - series: 'viresad_last_control_timestamp_seconds{job="viresad", instance="h4:9717"}'
        values: "0+120x10"
      - series: 'viresad_interval_seconds{job="viresad", instance="h4:9717"}'
        values: "5x10"
    alert_rule_test:
      - alertname: ViresadNoControlStep
        eval_time: 17m45s
        exp_alerts: []

  # h1: an xl sched-credit2 timeout every scrape; h2: one burst of 3 parse errors at 2 min;
  # h3: one xentop exit error every 4 minutes, so every 5-minute window holds one.
  - interval: 15s
    input_series:
      - series: 'viresad_backend_errors_total{job="viresad", instance="h1:9717", operation="set_cap", kind="timeout"}'
        values: "0+1x80"
      - series: 'viresad_backend_errors_total{job="viresad", instance="h2:9717", operation="poll", kind="parse"}'
        values: "0x8 3x72"
      - series: 'viresad_backend_errors_total{job="viresad", instance="h3:9717", operation="poll", kind="exit_status"}'
        values: "0x15 1x15 2x15 3x15 4x15 5x5"
    alert_rule_test:
      - alertname: ViresadBackendErrors
        eval_time: 5m  # h1 erring for 5 minutes: pending; h2's burst: pending
        exp_alerts: []
      - alertname: ViresadBackendErrors
        eval_time: 15m
        exp_alerts:
          - exp_labels:
              severity: warning
              job: viresad
              instance: "h1:9717"
              operation: set_cap
              kind: timeout
            exp_annotations:
              summary: "viresad on h1:9717: backend set_cap errors (timeout) for 10 minutes"
              runbook_url: "docs/operating.md#viresadbackenderrors"
          - exp_labels:
              severity: warning
              job: viresad
              instance: "h3:9717"
              operation: poll
              kind: exit_status
            exp_annotations:
              summary: "viresad on h3:9717: backend poll errors (exit_status) for 10 minutes"
              runbook_url: "docs/operating.md#viresadbackenderrors"

  # h1: writes fail every scrape (beside ok ones); h2: writes deferred every scrape;
  # h3: one failed write at 1 min; h4: refused writes (validation), not this alert's;
  # h5: one write deferred every 90 s, so every 2-minute window holds one.
  - interval: 15s
    input_series:
      - series: 'viresad_cap_writes_total{job="viresad", instance="h1:9717", result="error"}'
        values: "0+1x40"
      - series: 'viresad_cap_writes_total{job="viresad", instance="h1:9717", result="ok"}'
        values: "0+10x40"
      - series: 'viresad_cap_writes_total{job="viresad", instance="h2:9717", result="deferred"}'
        values: "0+2x40"
      - series: 'viresad_cap_writes_total{job="viresad", instance="h3:9717", result="error"}'
        values: "0x4 1x36"
      - series: 'viresad_cap_writes_total{job="viresad", instance="h4:9717", result="refused"}'
        values: "0+1x40"
      - series: 'viresad_cap_writes_total{job="viresad", instance="h5:9717", result="deferred"}'
        values: "0x5 1x5 2x5 3x5 4x5 5x5 6x5"
    alert_rule_test:
      - alertname: ViresadCapWritesFailing
        eval_time: 3m  # pending
        exp_alerts: []
      - alertname: ViresadCapWritesFailing
        eval_time: 8m
        exp_alerts:
          - exp_labels: {severity: warning, job: viresad, instance: "h1:9717", result: error}
            exp_annotations:
              summary: "viresad on h1:9717: cap writes error for 5 minutes"
              runbook_url: "docs/operating.md#viresadcapwritesfailing"
          - exp_labels: {severity: warning, job: viresad, instance: "h2:9717", result: deferred}
            exp_annotations:
              summary: "viresad on h2:9717: cap writes deferred for 5 minutes"
              runbook_url: "docs/operating.md#viresadcapwritesfailing"
          - exp_labels: {severity: warning, job: viresad, instance: "h5:9717", result: deferred}
            exp_annotations:
              summary: "viresad on h5:9717: cap writes deferred for 5 minutes"
              runbook_url: "docs/operating.md#viresadcapwritesfailing"

  # Per domain (CPUs; c = 0.8 unless said):
  #   web   usage 0.99 at cap 1.0, prediction / c = 1.24 > cap: held at a_max -> fires
  #   api   adaptive, saturated by throttling (usage 0.7 < 0.9 x cap), 1.0 / 0.85 > cap -> fires
  #   db    usage 0.48 near cap 0.5, but prediction / c = 0.5 = cap: not held -> no
  #   burst like web for 5 minutes, then usage 0.3 -> no
  #   free  usage 0.5, cap 0 (uncapped or unknown) -> no
  #   roomy usage 0.6 under cap 0.7 (86 %), prediction / c = 0.75 > cap: held, not full -> no
  - interval: 15s
    input_series:
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="web"}'
        values: "0.99x60"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="web"}'
        values: "0.99x60"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="web"}'
        values: "1x60"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="web"}'
        values: "0.8x60"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="api"}'
        values: "0.7x60"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="api"}'
        values: "1x60"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="api"}'
        values: "1x60"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="api"}'
        values: "0.85x60"
      - series: 'viresad_domain_saturated{job="viresad", instance="h1:9717", domain="api"}'
        values: "1x60"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="db"}'
        values: "0.48x60"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="db"}'
        values: "0.4x60"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="db"}'
        values: "0.5x60"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="db"}'
        values: "0.8x60"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="burst"}'
        values: "0.99x20 0.3x40"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="burst"}'
        values: "0.99x20 0.3x40"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="burst"}'
        values: "1x20 0.38x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="burst"}'
        values: "0.8x60"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="free"}'
        values: "0.5x60"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="free"}'
        values: "0.5x60"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="free"}'
        values: "0x60"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="free"}'
        values: "0.8x60"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="roomy"}'
        values: "0.6x60"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="roomy"}'
        values: "0.6x60"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="roomy"}'
        values: "0.7x60"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="roomy"}'
        values: "0.8x60"
    alert_rule_test:
      - alertname: ViresadDomainSaturated
        eval_time: 4m  # web, api and burst pending
        exp_alerts: []
      - alertname: ViresadDomainSaturated
        eval_time: 12m
        exp_alerts:
          - exp_labels: {severity: warning, job: viresad, instance: "h1:9717", domain: web}
            exp_annotations:
              summary: "Domain web on h1:9717 wants more CPU than its highest cap for 10 minutes"
              runbook_url: "docs/operating.md#viresaddomainsaturated"
          - exp_labels: {severity: warning, job: viresad, instance: "h1:9717", domain: api}
            exp_annotations:
              summary: "Domain api on h1:9717 wants more CPU than its highest cap for 10 minutes"
              runbook_url: "docs/operating.md#viresaddomainsaturated"
      - alertname: ViresadDomainAtFloor
        eval_time: 12m
        exp_alerts: []

  # Per domain (CPUs, c = 0.8):
  #   stuck  usage 0.2 at cap 0.2, prediction 0.1 (/ c = 0.125 < cap): held at a_min -> fires
  #   idle   usage 0.08 under cap 0.2 (a_min): an idle domain at its floor -> no
  #   rising usage 0.3 at cap 0.3, prediction / c = 0.375 > cap: the cap follows -> no
  #   step   like stuck for 2 minutes, then the prediction catches up -> no
  #   light  usage 0.15 under cap 0.2 (75 %), prediction / c = 0.15 < cap: not full -> no
  - interval: 15s
    input_series:
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="stuck"}'
        values: "0.2x40"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="stuck"}'
        values: "0.1x40"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="stuck"}'
        values: "0.2x40"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="idle"}'
        values: "0.08x40"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="idle"}'
        values: "0.08x40"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="idle"}'
        values: "0.2x40"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="rising"}'
        values: "0.3x40"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="rising"}'
        values: "0.3x40"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="rising"}'
        values: "0.3x40"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="step"}'
        values: "0.2x8 0.3x32"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="step"}'
        values: "0.1x8 0.3x32"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="step"}'
        values: "0.2x8 0.375x32"
      - series: 'viresad_domain_usage_cpus{job="viresad", instance="h1:9717", domain="light"}'
        values: "0.15x40"
      - series: 'viresad_domain_predicted_usage_cpus{job="viresad", instance="h1:9717", domain="light"}'
        values: "0.12x40"
      - series: 'viresad_domain_cap_cpus{job="viresad", instance="h1:9717", domain="light"}'
        values: "0.2x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="light"}'
        values: "0.8x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="stuck"}'
        values: "0.8x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="idle"}'
        values: "0.8x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="rising"}'
        values: "0.8x40"
      - series: 'viresad_domain_utilisation_target_ratio{job="viresad", instance="h1:9717", domain="step"}'
        values: "0.8x40"
    alert_rule_test:
      - alertname: ViresadDomainAtFloor
        eval_time: 1m30s  # stuck and step pending
        exp_alerts: []
      - alertname: ViresadDomainAtFloor
        eval_time: 8m
        exp_alerts:
          - exp_labels: {severity: warning, job: viresad, instance: "h1:9717", domain: stuck}
            exp_annotations:
              summary: "Domain stuck on h1:9717 is held at its lowest cap while using all of it"
              runbook_url: "docs/operating.md#viresaddomainatfloor"
      - alertname: ViresadDomainSaturated
        eval_time: 8m
        exp_alerts: []
