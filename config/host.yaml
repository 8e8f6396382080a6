# viresad on a Xen Dom0. Install as /etc/viresad/host.yaml; see README "Running on Xen".
# Units: percent of ONE physical CPU (100 = one pCPU; a 2-vCPU guest ranges 0..200).

backend: xen
xen:
  xl: /usr/sbin/xl            # absolute paths: PATH is never searched
  xentop: /usr/sbin/xentop
  timeout_s: 5                # per xl call

sample_period: 1              # seconds between xentop frames (whole seconds)
interval: 5                   # seconds per control step (a multiple of sample_period)

# Defaults for every guest (the paper's values).
controller:
  filter: mcckf               # kalman | hinf | mcckf | last | adaptive (README)
  p0: 10                      # initial error covariance, %^2
  w0: 4                       # process noise until `window` intervals exist, %^2
  v: 1                        # measurement noise, %^2
  window: 5                   # T, intervals in the process-noise window
  theta: 0.7                  # hinf only; must be < 1/v
  sigma: 100                  # mcckf only, kernel size in %
  c: 0.8                      # cap = prediction / c (25 % headroom)
  a_min: 20                   # never cap below this
  a_max: 100                  # never cap above this (and never above 100 x max vCPUs)
  clamp_state: true           # keep the estimate within [0, a_max]
  floor_at_usage: false       # true: never cap below the usage just measured
  # filter: adaptive only (viresad's controller; README "viresad's own controller")
  predictor: kalman           # the paper's filter that predicts
  target_exceedance: 0.05     # wanted share of intervals whose usage reaches the cap
  error_window: 24            # intervals of prediction errors behind the choice of c
  c_min: 0.5                  # c is chosen in [c_min, c_max]
  c_max: 0.85
  estimate_v: true            # V from the recent spread of usage (never below v)
  v_window: 24
  saturation_margin: 0.1      # usage >= 90 % of the cap: saturated (demand unknown)
  throttle_threshold: 0.5     # cgroup backend: this share of CFS periods throttled
  saturation_growth: 1.5      # a saturated guest's next cap >= 1.5 x its cap
  max_drop: 0.5               # a cap falls by at most half per interval

# Per-guest overrides, by xl domain name.
domains: {}
#  bigguest: {a_max: 400}

# Guests estimated jointly (MIMO); a grouped guest takes its group's parameters.
groups: {}
#  rubis:
#    domains: [rubis-web, rubis-db]
#    filter: hinf
#    theta: 0.1

# Never touched (Domain-0 never is, whatever this says).
exclude: []

dry_run: false                # true: compute and export everything, write no cap
min_cap_change: 1             # skip writes that move a cap by less (percent points)
on_exit: leave                # leave | restore (caps found at start) | uncap
log_level: info
metrics:
  listen: "127.0.0.1:9717"    # "" disables; loopback only by default
