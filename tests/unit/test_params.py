"""Each controller parameter is declared once; validation, flags, docs and host.yaml follow."""

from dataclasses import fields

import pytest
from support.paths import REPO

from viresad import configdoc
from viresad.cli import _parser, _replay_plan, main
from viresad.config import Config, load
from viresad.declare import bounds, check, declaration, default, scalar
from viresad.params import ADAPTIVE, GROUP_DEFAULT_THETA, FilterParams, group_params

PARAMS = {f.name: f for f in fields(FilterParams)}
RANGED = [f for f in PARAMS.values() if bounds(f)]
EXPERIMENT_FLAGS = [f for f in PARAMS.values() if f.name != "filter"]  # --filters chooses


def problems_of(**values):
    return dict(FilterParams(**values).problems())


@pytest.mark.parametrize("f", PARAMS.values(), ids=PARAMS)
def test_every_parameter_is_declared_and_its_default_is_valid(f):
    d = declaration(f)
    assert d["help"], f"{f.name} has no help text"
    assert scalar(f)[0] in (bool, int, float, str), f"{f.name}: {f.type} is not a scalar"
    assert check(f, default(f)) is None
    assert FilterParams().problems() == []


@pytest.mark.parametrize("f", RANGED, ids=[f.name for f in RANGED])
def test_declared_ranges_are_enforced_with_the_declared_wording(f):
    d = declaration(f)
    step = 1 if scalar(f)[0] is int else 1e-3
    inside, outside = [], []
    for bound, is_open, sign in (
        (d["minimum"], d["min_open"], -1),
        (d["maximum"], d["max_open"], 1),
    ):
        if bound is None:
            continue
        (outside if is_open else inside).append(bound)
        outside.append(bound + sign * step)
    for value in outside:
        message = problems_of(**{f.name: value}).get(f.name, "")
        assert message.startswith("must be") and bounds(f) in message, (value, message)
        assert message.endswith(f"got {value!r}")
    for value in inside:
        assert check(f, value) is None, value


@pytest.mark.parametrize(
    ("values", "name", "fragment"),
    [
        ({"clamp_state": 1}, "clamp_state", "must be true or false, got 1"),
        ({"filter": "psychic"}, "filter", "must be one of kalman, hinf, mcckf, last, adaptive"),
        ({"predictor": ADAPTIVE}, "predictor", "must be one of kalman, hinf, mcckf, last,"),
        ({"window": 2.5}, "window", "must be an integer in [2, 1000], got 2.5"),
        ({"window": True}, "window", "must be an integer"),
        ({"p0": float("nan")}, "p0", "must be in (0, 1000000000], got nan"),
        ({"c": float("inf")}, "c", "must be in (0, 1], got inf"),
        ({"sigma": "100"}, "sigma", "must be in (0, 1000000], got '100'"),
    ],
)
def test_wrong_types_are_refused(values, name, fragment):
    assert fragment in problems_of(**values).get(name, ""), problems_of(**values)


@pytest.mark.parametrize(
    ("values", "name", "fragment"),
    [
        ({"filter": "hinf", "theta": 1.0}, "theta", "must be < 1/v = 1 for hinf, got 1.0"),
        ({"filter": "hinf", "v": 4.0, "theta": 0.3}, "theta", "< 1/v = 0.25"),
        ({"filter": ADAPTIVE, "predictor": "hinf", "theta": 1.5}, "theta", "1/v"),
        ({"a_min": 80.0, "a_max": 50.0}, "a_min", "must be <= a_max (50), got 80"),
        ({"x0": 150.0}, "x0", "must be in [0, a_max = 100], got 150.0"),
        ({"c_min": 0.9, "c_max": 0.8}, "c_min", "must be <= c_max (0.8), got 0.9"),
    ],
)
def test_rules_between_parameters(values, name, fragment):
    assert fragment in problems_of(**values).get(name, ""), problems_of(**values)


def test_rules_between_parameters_hold_at_their_limits():
    assert problems_of(filter="kalman", theta=5.0) == {}  # theta < 1/v binds hinf only
    assert problems_of(filter="hinf", theta=0.99) == {}
    assert problems_of(a_min=50.0, a_max=50.0, x0=50.0, c_min=0.7, c_max=0.7) == {}
    # a rule between two fields is not reported on top of a bad field
    assert set(problems_of(a_min=80.0, a_max=-1.0)) == {"a_max"}


def test_group_params_theta_default_and_adaptive_refusal():
    base = FilterParams(theta=0.7, c=0.6)
    assert group_params(base, {}).theta == GROUP_DEFAULT_THETA
    assert group_params(base, {"theta": 0.3, "filter": "hinf"}).theta == 0.3
    assert group_params(base, {"filter": "hinf"}).c == 0.6
    adaptive = FilterParams(filter=ADAPTIVE)
    assert adaptive.problems() == []
    assert dict(adaptive.problems(grouped=True)) == {
        "filter": "adaptive is per domain (SISO) only; give a MIMO group one of the paper's filters"
    }


def test_config_and_replay_apply_the_same_group_rule(tmp_path):
    path = tmp_path / "host.yaml"
    path.write_text(
        "controller: {theta: 0.5}\n"
        "groups:\n  app: {domains: [web, db]}\n  own: {domains: [a, b], theta: 0.3}\n"
    )
    app, own = (g.params for g in load(path).groups)
    assert (app.theta, own.theta) == (GROUP_DEFAULT_THETA, 0.3)

    def group_theta(*flags):
        args = _parser().parse_args(["replay", "t.csv", *flags, "--group", "g=a,b"])
        return _replay_plan(args, Config())[1].groups[0].params.theta

    assert group_theta() == GROUP_DEFAULT_THETA
    assert group_theta("--theta", "0.3") == 0.3


def _flag_sample(f):
    kind = scalar(f)[0]
    flag = f"--{f.name.replace('_', '-')}"
    if kind is bool:
        return [f"--no-{flag[2:]}"], False
    if declaration(f)["choices"]:
        return [flag, declaration(f)["choices"][-1]], declaration(f)["choices"][-1]
    return [flag, "7" if kind is int else "0.25"], kind("7" if kind is int else "0.25")


@pytest.mark.parametrize("f", PARAMS.values(), ids=PARAMS)
def test_every_parameter_is_a_replay_flag(f):
    argv, expected = _flag_sample(f)
    parsed = getattr(_parser().parse_args(["replay", "t.csv", *argv]), f.name)
    assert parsed == expected and type(parsed) is type(expected)
    assert getattr(_parser().parse_args(["replay", "t.csv"]), f.name) is None  # not given


@pytest.mark.parametrize("f", EXPERIMENT_FLAGS, ids=[f.name for f in EXPERIMENT_FLAGS])
def test_every_parameter_but_filter_is_an_experiment_flag(f):
    argv, expected = _flag_sample(f)
    assert getattr(_parser().parse_args(["experiment", *argv]), f.name) == expected


def test_experiment_flags_set_and_check_the_parameters(capsys):
    args = ["experiment", "--filters", "last"]
    assert main(args) == 0
    default_table = capsys.readouterr().out
    assert main([*args, "--c", "0.5"]) == 0
    assert capsys.readouterr().out != default_table
    assert main(["experiment", "--filters", "kalman,hinf", "--theta", "1.5"]) == 2
    assert "controller hinf: --theta must be < 1/v" in capsys.readouterr().err


def test_flag_help_is_the_declared_help(capsys):
    with pytest.raises(SystemExit):
        _parser().parse_args(["replay", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in PARAMS.values():
        assert " ".join(declaration(f)["help"].split()) in text, f.name


def test_host_yaml_lists_every_parameter_at_its_declared_default():
    host = REPO / "config" / "host.yaml"
    lines = host.read_text().splitlines()
    start = lines.index("controller:") + 1
    end = next(i for i in range(start, len(lines)) if not lines[i].startswith("  "))
    keys = [line for line in lines[start:end] if not line.lstrip().startswith("#")]
    expected = configdoc.controller_block()
    assert keys == expected, (
        "config/host.yaml's controller: block differs from the declarations in "
        "viresad/params.py; its key lines must be (python -m viresad.configdoc "
        "--host-controller):\n" + "\n".join(expected)
    )
    assert load(host).controller == FilterParams()


def test_configuration_reference_is_generated():
    committed = (REPO / "docs" / "configuration.md").read_text()
    assert committed == configdoc.markdown(), (
        f"docs/configuration.md is stale: regenerate it with `{configdoc.REGENERATE}`"
    )


def test_configuration_reference_names_every_key():
    text = configdoc.markdown()
    for name in PARAMS:
        assert f"| `{name}` |" in text
