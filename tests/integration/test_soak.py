"""A short soak: 1,000 domains with churn and injected faults; every invariant holds."""

from support.soak import run_soak


def test_soak_1000_domains_churn_and_faults():
    report = run_soak(domains=1000, intervals=60, seed=3, fault_every=4)
    assert report.crashes == 0
    assert report.violations == []
    assert report.writes_checked > 1000
    assert sum(report.faults.values()) >= 10
    assert report.recoveries > 0
    assert report.recoveries_within_one_interval == report.recoveries
    assert report.domain_intervals > 50_000
    assert set(report.churn) >= {"add", "remove", "reboot", "migrate"}
