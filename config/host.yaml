# viresad on a Xen Dom0. Install as /etc/viresad/host.yaml; see docs/operating.md.
# Every key, its default and range: docs/configuration.md.
# Units: percent of ONE physical CPU (100 = one pCPU; a 2-vCPU guest ranges 0..200).

backend: xen
xen:
  xl: /usr/sbin/xl            # absolute paths: PATH is never searched
  xentop: /usr/sbin/xentop
  timeout_s: 5                # per xl call

sample_period: 1              # seconds between xentop frames (whole seconds)
interval: 5                   # seconds per control step (a multiple of sample_period)

# Defaults for every guest (the paper's values; each line is its key's declaration).
controller:
  filter: mcckf               # the paper's filter that predicts usage, or adaptive (viresad's own)
  p0: 10                      # initial error covariance P(0|0) [%^2]
  w0: 4                       # process noise W used until `window` differences exist [%^2]
  v: 1                        # measurement noise V [%^2]
  window: 5                   # T, the length of the process-noise sliding window [intervals]
  theta: 0.7                  # H-infinity bound (J < 1/theta); < 1/v when hinf predicts
  sigma: 100                  # MCC-KF Gaussian kernel size [%]
  c: 0.8                      # allocation = prediction / c (0.8: 25 % headroom)
  a_min: 20                   # lowest allocation, at most a_max [%]
  a_max: 100                  # highest allocation (never above 100 x the domain's vCPUs either) [%]
  x0: null                    # initial estimate, at most a_max; null: a_max (first cap = a_max) [%]
  clamp_state: true           # keep the posterior estimate in [0, a_max]
  floor_at_usage: false       # never allocate below the usage just measured (authors' code)
  # filter: adaptive only (viresad's controller; docs/research.md)
  predictor: kalman           # adaptive: the paper's filter that predicts
  estimate_v: true            # adaptive: V from the recent spread of usage, never below `v`
  v_window: 24                # adaptive: memory of the online V estimate (its step: 2 / v_window) [intervals]
  target_exceedance: 0.05     # adaptive: wanted share of intervals whose usage exceeds the allocation
  error_window: 48            # adaptive: prediction errors behind the headroom (their 1 - target quantile) [intervals]
  calibration_gain: 1         # adaptive: headroom added per exceedance beyond the target, in interquartile ranges of the errors (0: the window's quantile alone)
  c_min: 0.1                  # adaptive: most headroom, allocation <= prediction / c_min; <= c_max
  c_max: 1                    # adaptive: least headroom, allocation >= prediction / c_max
  saturation_margin: 0.1      # adaptive: usage >= (1 - margin) x cap counts as saturated
  throttle_threshold: 0.5     # adaptive, cgroup backend: throttled share of CFS periods => saturated
  saturation_growth: 1.5      # adaptive: a saturated domain's next cap >= growth x cap in force
  max_drop: 0.5               # adaptive: a cap falls by at most this share of itself per interval (once 5 errors exist: the first caps fall to the predictor's x / c at once)
  equations: printed          # the filters' equations as printed in the paper, or as in the authors' code
  process_noise: window       # W(k) from the last `window` usage differences, or fixed: W = w0 at every interval
  guard: probe                # probe: raise the cap of a domain pinned at it until usage stops following; off: the paper's filters exactly
  guard_min_ratio: 0.65       # guard: usage / cap at or above this share can count as pinned (tracking the cap, or flat samples until r is learned)
  guard_margin: 0.05          # guard: usage >= (1 - margin) x cap is pinned; a probe is followed when usage rises by margin x the old cap
  guard_flat: 0.05            # guard: 1-s samples with a std-dev <= min(this, 0.002) x cap, two intervals running, count as pinned
  guard_growth: 1.5           # guard: a probe's next cap >= growth x the cap in force
  guard_reflex_polls: 0       # guard: 1-s polls running at the cap after which the cap rises by guard_growth at once, within the interval (0, the default: only at the interval's end; reflex.py) [polls]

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
