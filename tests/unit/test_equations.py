"""`equations: printed | code` and `process_noise: window | fixed` (issue 13).

With the authors' code equations and W held at their W = c^2 Q = 2.56, `viresad replay` of the
authors' own closed-loop runs (../shared/data/viresa-rubis/controlled/) reproduces the
allocations their controllers computed; the steady-state gains are theirs.
"""

import csv
import math

import numpy as np
import pytest
from support.paths import REPO, shared_path

from viresad import filters
from viresad.cli import main
from viresad.config import ConfigError, load
from viresad.filters.bank import MimoGroup, SisoBank, gain_function
from viresad.filters.reference import ScalarFilter, gain_table
from viresad.params import EQUATIONS, NO_MIMO_CODE_FORM, FilterParams, group_params

CONTROLLED = shared_path() / "data" / "viresa-rubis" / "controlled"
RUNS = {
    "kalman": "kalman-2017-05-18-201233.csv",
    "hinf": "hinf-2017-05-18-201700.csv",
    "mcckf": "mcckf-2017-05-18-202358.csv",
}
# The authors' parameters in this project's units (README of the controlled runs)
AUTHORS = ["--equations", "code", "--process-noise", "fixed", "--w0", "2.56", "--v", "1"]
AUTHORS += ["--theta", "0.7", "--c", "0.8", "--a-min", "1"]
AUTHORS_PARAMS = {
    "equations": "code",
    "process_noise": "fixed",
    "w0": 2.56,
    "v": 1.0,
    "theta": 0.7,
    "c": 0.8,
    "a_min": 1.0,
}
# Their recorded runs' constant usage gains (README of the controlled runs, to 4 decimals)
RECORDED_GAIN = {"kalman": 0.7690, "hinf": 0.9206, "mcckf": 0.6718}


def steady_gain(params: FilterParams, steps: int = 200) -> float:
    """K(k) after `steps` intervals of a noisy trace (fixed W: the gain ignores the data)."""
    bank = SisoBank()
    slot = bank.add(params)
    rng = np.random.default_rng(1)
    gain = math.nan
    for y in 40 + 5 * rng.standard_normal(steps):
        gain = float(bank.step(np.array([slot]), np.array([y])).gain[0])
    return gain


@pytest.mark.parametrize("name", sorted(RUNS))
def test_replay_reproduces_the_authors_controlled_run(tmp_path, capsys, name):
    source = CONTROLLED / RUNS[name]
    if not source.is_file():
        pytest.skip(f"{source} absent (set VIRESAD_SHARED to the shared reference set)")
    rows = list(csv.DictReader(source.open()))
    trace = tmp_path / "trace.csv"
    with trace.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "domain", "usage"])
        w.writerows([r["time"], r["domain"], r["usage"]] for r in rows)
    out = tmp_path / "out.csv"
    assert main(["replay", str(trace), "--filter", name, *AUTHORS, "--out", str(out)]) == 0
    capsys.readouterr()
    ours = [float(r["allocation"]) for r in csv.DictReader(out.open())]
    theirs = [float(r["allocation_after"]) for r in rows]
    assert len(ours) == len(theirs) == 98
    # from the 10th interval on (the start-up differs: their first allocation is not ours)
    worst = max(abs(a - b) for a, b in zip(ours[9:], theirs[9:], strict=True))
    assert worst < 0.01, (name, worst)
    assert abs(ours[0] - theirs[0]) > 0.01  # the check can fail: the first interval differs


@pytest.mark.parametrize("name", sorted(RECORDED_GAIN))
def test_steady_state_gain_is_the_authors(name):
    params = FilterParams(filter=name, **AUTHORS_PARAMS)
    assert steady_gain(params) == pytest.approx(RECORDED_GAIN[name], abs=5e-5)
    ref = ScalarFilter(params)
    for y in np.linspace(20, 60, 200):
        ref.step(float(y))
    assert ref.gain == pytest.approx(RECORDED_GAIN[name], abs=5e-5)


def test_printed_equations_do_not_give_the_authors_gains():
    printed = {**AUTHORS_PARAMS, "equations": "printed"}
    gains = {n: steady_gain(FilterParams(filter=n, **printed)) for n in RECORDED_GAIN}
    assert gains["kalman"] == pytest.approx(0.7690, abs=5e-5)  # the same in both
    assert gains["hinf"] > 1.5  # theta P-: above 1
    assert gains["mcckf"] == pytest.approx(0.7690, abs=1e-3)  # sigma = 100: L near 1


def test_fixed_process_noise_makes_the_gain_independent_of_the_data():
    params = FilterParams(filter="kalman", process_noise="fixed", w0=2.56)
    bank = SisoBank()
    a, b = bank.add(params), bank.add(params)
    rng = np.random.default_rng(2)
    for _ in range(30):
        r = bank.step(np.array([a, b]), np.array([30.0, 20 + 60 * rng.random()]))
        assert r.gain[0] == r.gain[1]
    windowed = SisoBank()
    c = windowed.add(FilterParams(filter="kalman", w0=2.56))
    gains = {
        float(windowed.step(np.array([c]), np.array([y])).gain[0]) for y in rng.random(30) * 60
    }
    assert len(gains) > 10  # the window's W follows the data


@pytest.mark.parametrize("name", filters.PAPER_FILTERS)
@pytest.mark.parametrize("equations", EQUATIONS)
@pytest.mark.parametrize("noise", ["window", "fixed"])
def test_bank_agrees_with_reference(name, equations, noise):
    params = FilterParams(filter=name, equations=equations, process_noise=noise, sigma=20.0)
    bank = SisoBank()
    slot = bank.add(params)
    ref = ScalarFilter(params)
    rng = np.random.default_rng(3)
    for y in np.clip(40 + np.cumsum(8 * rng.standard_normal(80)), 0, 120):
        r = bank.step(np.array([slot]), np.array([y]))
        x_ref, a_ref = ref.step(float(y))
        assert float(r.prediction[0]) == pytest.approx(x_ref, rel=1e-9, abs=1e-9)
        assert float(r.allocation[0]) == pytest.approx(a_ref, rel=1e-9, abs=1e-9)
        assert float(r.gain[0]) == pytest.approx(ref.gain, rel=1e-9, abs=1e-12)


def test_one_bank_runs_printed_and_code_domains_side_by_side():
    kinds = [(n, e) for n in ("kalman", "hinf", "mcckf") for e in EQUATIONS]
    params = [FilterParams(filter=n, equations=e, **_fixed()) for n, e in kinds]
    bank = SisoBank()
    slots = np.array([bank.add(p) for p in params])
    refs = [ScalarFilter(p) for p in params]
    rng = np.random.default_rng(4)
    for _ in range(40):
        y = 20 + 60 * rng.random(len(params))
        r = bank.step(slots, y)
        expected = [ref.step(float(v))[1] for ref, v in zip(refs, y, strict=True)]
        np.testing.assert_allclose(r.allocation, expected, rtol=1e-9)
    gains = dict(zip(kinds, r.gain, strict=True))
    assert gains["kalman", "code"] == gains["kalman", "printed"]
    assert gains["hinf", "code"] != pytest.approx(gains["hinf", "printed"])
    assert gains["mcckf", "code"] != pytest.approx(gains["mcckf", "printed"])


def _fixed() -> dict:
    return {"process_noise": "fixed", "w0": 2.56, "a_min": 1.0}


def test_mimo_code_forms():
    # H-infinity: the authors' MIMO code multiplies theta by P- as printed
    assert gain_function("hinf", "code", "mimo") is gain_function("hinf", "printed", "mimo")
    assert gain_function("kalman", "code", "mimo") is gain_function("kalman", "printed", "mimo")
    for name in filters.PAPER_FILTERS:  # the config's list matches the filter modules
        unknown = getattr(filters.get(name), "mimo_gain_code", "same") is None
        assert unknown == (name in NO_MIMO_CODE_FORM), name
    code = group_params(FilterParams(filter="mcckf", equations="code"), {})
    assert [k for k, _ in code.problems(grouped=True)] == ["equations"]
    assert code.problems(grouped=False) == []
    with pytest.raises(ValueError, match="mcckf has no MIMO form for equations: code"):
        MimoGroup(code, 2)
    group = MimoGroup(group_params(FilterParams(filter="hinf", **_fixed()), {}), 2)
    for _ in range(10):
        group.step(np.array([30.0, 50.0]))
    assert np.allclose(group.p_prior - group.p_post, 2.56 * np.eye(2))  # W = W0 I held


def test_config_keys_per_domain_and_group(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text(
        "controller: {equations: code}\n"
        "domains:\n  web: {process_noise: fixed}\n  db: {equations: printed}\n"
        "groups:\n  app: {domains: [a, b], filter: hinf, process_noise: fixed}\n"
    )
    cfg = load(path)
    web, db = cfg.params_for("web"), cfg.params_for("db")
    assert (web.equations, web.process_noise) == ("code", "fixed")
    assert (db.equations, db.process_noise) == ("printed", "window")
    group = cfg.effective_params("a")
    assert (group.equations, group.process_noise) == ("code", "fixed")
    path.write_text("groups:\n  app: {domains: [a, b], filter: mcckf, equations: code}\n")
    with pytest.raises(ConfigError) as exc:
        load(path)
    assert "equations" in str(exc.value) and "no MIMO form" in str(exc.value)


def test_hinf_code_existence_condition():
    # the code's bracket 1 - theta + P-/V is positive for every P- when theta < 1, whatever V
    assert FilterParams(filter="hinf", equations="code", v=2.0, theta=0.7).problems() == []
    bad = FilterParams(filter="hinf", equations="code", theta=1.0).problems()
    assert bad == [("theta", "must be < 1 for hinf with equations: code, got 1.0")]
    assert FilterParams(filter="hinf", v=2.0, theta=0.7).problems()[0][0] == "theta"


def test_defaults_are_printed_and_window(tmp_path, capsys):
    assert (FilterParams().equations, FilterParams().process_noise) == ("printed", "window")
    trace = tmp_path / "t.csv"
    rng = np.random.default_rng(5)
    trace.write_text(
        "time,domain,usage\n"
        + "".join(f"{5 * k},web,{20 + 60 * rng.random():.2f}\n" for k in range(60))
    )
    outs = []
    for extra in ([], ["--equations", "printed", "--process-noise", "window"], AUTHORS):
        out = tmp_path / f"out{len(outs)}.csv"
        assert main(["replay", str(trace), "--filter", "hinf", *extra, "--out", str(out)]) == 0
        outs.append(out.read_text())
    capsys.readouterr()
    assert outs[0] == outs[1]
    assert outs[0] != outs[2]


def test_paper_notes_gain_table_is_generated():
    notes = (REPO / "docs" / "paper-notes.md").read_text()
    assert gain_table() in notes, "regenerate it: python -m viresad.filters.reference"
