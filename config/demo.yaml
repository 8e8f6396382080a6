# viresad on a simulated host: no Xen needed. `viresad --config config/demo.yaml`
# Two guests follow the paper's workload WL1 (700 clients, +500 during samples 10-25 and
# 30-45), a third a sine under `filter: adaptive`; the simulated clock runs 5x faster than
# real time, so a control interval (5 simulated seconds) passes every second.
# Every key, its default and range: docs/configuration.md.
backend: fake
fake:
  speedup: 5
  seed: 1
  domains:
    web:
      vcpus: 1
      demand: {model: wl1, clients: 700, step_clients: 500, pct_per_client: 0.05}
    db:
      vcpus: 1
      demand: {model: wl1, clients: 700, step_clients: 500, pct_per_client: 0.03}
    batch:
      vcpus: 2
      demand: {model: sine, pct: 60, amplitude_pct: 30, period_s: 300}
sample_period: 1
interval: 5
controller:
  filter: mcckf
  c: 0.8
  a_min: 20
  a_max: 100
domains:
  batch: {a_max: 200, filter: adaptive}   # viresad's own controller, next to the paper's
metrics:
  listen: "127.0.0.1:9717"
state_file: ""    # a simulated host has no operator's caps to keep across restarts
