# Alerting rules for viresad. Load with `rule_files: [viresad-rules.yml]` in prometheus.yml.
# Each alert's runbook (what it means, what to check, what to do) is in docs/operating.md,
# section "Dashboard and alerts", under the alert's name (runbook_url is that anchor).
# Unit tests: contrib/prometheus/viresad-rules.test.yml (`promtool test rules`).
#
# Assumed: the scrape job of the daemons is named "viresad" (only the two `up` alerts use
# it; edit their selector if yours differs). ViresadNoControlStep reads each daemon's own
# control interval from viresad_interval_seconds.
# viresad exports neither a_min nor a_max: the two per-domain alerts infer "held at a bound"
# from the series it does export, cap vs prediction / c (see the runbook).
groups:
  - name: viresad
    rules:
      - alert: ViresadDown
        # The scrape fails: the daemon is stopped, crashed or restarting, or /metrics is off.
        expr: up{job="viresad"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "viresad on {{ $labels.instance }} is down: /metrics cannot be scraped"
          runbook_url: "docs/operating.md#viresaddown"

      - alert: ViresadMetricsAbsent
        # No viresad target at all: gone from service discovery or from the scrape config.
        expr: absent(up{job="viresad"})
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "No viresad target is scraped (job viresad)"
          runbook_url: "docs/operating.md#viresadmetricsabsent"

      - alert: ViresadNoControlStep
        # At scrape time (the sample's own timestamp, so the scrape interval does not
        # matter), the last completed control step is more than 3 of the daemon's intervals
        # (viresad_interval_seconds, its config key `interval`) old.
        expr: >-
          timestamp(viresad_last_control_timestamp_seconds)
          - viresad_last_control_timestamp_seconds > 3 * viresad_interval_seconds
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "viresad on {{ $labels.instance }} has completed no control step for more than 3 intervals"
          runbook_url: "docs/operating.md#viresadnocontrolstep"

      - alert: ViresadBackendErrors
        # Errors in every 5-minute window for 10 minutes: a lasting fault, not a blip
        # (single faults are normal and survived; they are only counted).
        expr: >-
          sum by (instance, job, operation, kind) (increase(viresad_backend_errors_total[5m])) > 0
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "viresad on {{ $labels.instance }}: backend {{ $labels.operation }} errors ({{ $labels.kind }}) for 10 minutes"
          runbook_url: "docs/operating.md#viresadbackenderrors"

      - alert: ViresadCapWritesFailing
        # Cap writes that failed (result="error") or did not fit in the interval's time
        # budget (result="deferred") in every 2-minute window for 5 minutes.
        expr: >-
          sum by (instance, job, result)
          (increase(viresad_cap_writes_total{result=~"error|deferred"}[2m])) > 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "viresad on {{ $labels.instance }}: cap writes {{ $labels.result }} for 5 minutes"
          runbook_url: "docs/operating.md#viresadcapwritesfailing"

      - alert: ViresadDomainSaturated
        # The domain uses its whole cap (adaptive: viresad_domain_saturated; any filter: usage
        # >= 90 % of the cap) and the controller asked for more than the cap it set
        # (prediction / c above the cap by more than a rounding step): the cap is held at
        # a_max, or at 100 x the domain's vCPUs. A cap of 0 is "uncapped or unknown".
        expr: >-
          (
            viresad_domain_saturated == 1
            or viresad_domain_usage_cpus >= 0.9 * viresad_domain_cap_cpus
          )
          and viresad_domain_cap_cpus > 0
          and viresad_domain_predicted_usage_cpus / viresad_domain_utilisation_target_ratio
            > viresad_domain_cap_cpus + 0.02
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Domain {{ $labels.domain }} on {{ $labels.instance }} wants more CPU than its highest cap for 10 minutes"
          runbook_url: "docs/operating.md#viresaddomainsaturated"

      - alert: ViresadDomainAtFloor
        # The domain uses its whole cap while the cap is above what the controller asked for
        # (prediction / c below the cap): the cap is held at its floor, a_min (or, with
        # floor_at_usage, the usage; adaptive: its max_drop limit), and the prediction is not
        # following the usage up.
        expr: >-
          viresad_domain_cap_cpus > 0
          and viresad_domain_usage_cpus >= 0.9 * viresad_domain_cap_cpus
          and viresad_domain_predicted_usage_cpus / viresad_domain_utilisation_target_ratio
            < viresad_domain_cap_cpus - 0.02
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Domain {{ $labels.domain }} on {{ $labels.instance }} is held at its lowest cap while using all of it"
          runbook_url: "docs/operating.md#viresaddomainatfloor"
