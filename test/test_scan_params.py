"""The scan's node parameters come from one declaration (scan/params.py): the round trip
spec -> overrides -> node parameters -> spec, the node defaults, the descriptors, the node table."""

import dataclasses

import pytest

from piezo_scanner.recordings.analysis import spec_of_overrides
from piezo_scanner.ros.parameters import (
    NODE_DEFAULTS,
    NODE_OVERRIDES,
    NODE_PARAMS,
    NODES,
    OTHER_NODE_PARAMS,
    PHYSICS,
    SPECS,
    node_defaults,
    package_defaults,
    read_only,
    takes,
)
from piezo_scanner.ros.run_graph import overrides
from piezo_scanner.scan import params as scan_params
from piezo_scanner.scan.spec import ScanSpec

RATE_HZ = 20000.0

SPECS_TO_TRY = [
    ScanSpec(
        duration_s=0.1,
        feedforward="closed-loop",
        ff_model="continuous",
        y_amplitude=5.0,
        frame_s=0.05,
        amplitude=45.0,
        harmonics=7,
        shift_rad_s=1500.0,
        perturb=0.95,
    ),
    ScanSpec(
        duration_s=0.2,
        waveform="sweep",
        amplitude=10.0,
        band_low_hz=50.0,
        band_high_hz=4000.0,
        excite="y",
        period_samples=4096,
        controller="off",
    ),
    ScanSpec(duration_s=0.2, waveform="multisine", amplitude=8.0, excite="xy", controller="ppf"),
    ScanSpec(
        duration_s=0.05,
        controller="off",
        feedforward="open-loop",
        ff_model="fitted",
        ff_fit_file="/tmp/fit.json",
    ),
    ScanSpec(),
    ScanSpec(controller="irc", law_params={"feedthrough_factor": 3.0, "gain_rad_s": 5000.0}),
    ScanSpec(
        controller="examples/velocity_feedback.py:VelocityFeedback", law_params={"gain": 1e-5}
    ),
]


def _node_params(node: str, ov: dict) -> dict:
    """A node's parameters when `piezo-scanner run` starts it: its defaults and the overrides it
    takes."""
    p = node_defaults(node)
    p.update({k: v for k, v in ov.items() if takes(k, NODE_OVERRIDES[node])})
    return p


def _fields_carried() -> set[str]:
    """The ScanSpec fields the parameters of scan_params.PARAMS carry, law_params (carried by
    the law's own law.* parameters) and inject (by the plant's inject.* parameters)."""
    return {p.field for p in scan_params.PARAMS if p.field is not None} | {"law_params", "inject"}


@pytest.mark.parametrize(
    "spec", SPECS_TO_TRY, ids=lambda s: f"{s.waveform}-{s.controller}-{s.feedforward}"
)
def test_a_spec_round_trips_through_the_node_parameters(spec):
    n = int(round(spec.duration_s * RATE_HZ))
    ov = overrides(spec, n, RATE_HZ)
    # as the generator sees it: all but perturb (the plant's; the generator keeps ScanSpec's default
    # there)
    gen = dataclasses.asdict(scan_params.spec_from_params(_node_params("raster_generator", ov)))
    want = dataclasses.asdict(spec)
    for name in _fields_carried() - {"perturb"}:
        assert gen[name] == want[name] and type(gen[name]) is type(want[name]), name
    # as a recording's analysis sees it: all of it
    assert spec_of_overrides(ov) == spec
    assert _node_params("plant_emulator", ov)["perturb"] == spec.perturb


def test_every_spec_field_is_a_node_parameter_or_said_not_to_be():
    assert _fields_carried() == {f.name for f in dataclasses.fields(ScanSpec)}


def test_the_special_cases():
    p = dict(scan_params.defaults())
    spec = scan_params.spec_from_params(p)
    assert spec.duration_s == scan_params.ENDLESS_DURATION_S  # 0: endless
    assert spec.frame_s is None  # 0: the duration
    assert scan_params.spec_from_params({**p, "controller.enabled": False}).controller == "off"
    assert scan_params.overrides(ScanSpec(controller="off"))["controller.type"] == "pvpf"
    assert scan_params.overrides(ScanSpec(frame_s=None))["scan.frame_s"] == 0.0
    assert scan_params.overrides(ScanSpec(), duration_s=2.0)["scan.duration_s"] == 2.0


def test_node_defaults_are_scanspecs_where_the_table_does_not_say_otherwise():
    spec_defaults = {f.name: f.default for f in dataclasses.fields(ScanSpec)}
    encoded = scan_params.overrides(ScanSpec())
    for p in scan_params.PARAMS:
        assert NODE_DEFAULTS[p.name] == p.default
        if p.field is None:
            continue
        if p.differs:
            assert p.default != encoded[p.name], p.name
        else:
            assert p.default == encoded[p.name], p.name
            assert type(p.default) is type(encoded[p.name]), p.name
    assert NODE_DEFAULTS["scan.duration_s"] == 0.0 and spec_defaults["duration_s"] == 0.25
    # the package's defaults: the config's controller design, the table's scan
    pkg = package_defaults()
    assert all(pkg[k] == NODE_DEFAULTS[k] for k in NODE_DEFAULTS if k.startswith("scan."))


def test_every_parameter_a_loop_node_declares_is_described_with_a_range():
    for node in NODES:
        for name, value in node_defaults(node).items():
            if takes(name, PHYSICS) and name not in SPECS:
                # the physics: described by config/voltage.yaml (the descriptor says so), read-only
                continue
            assert name in SPECS, (node, name)
            p = SPECS[name]
            assert p.description, (node, name)
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                assert p.low is not None and p.high is not None, (node, name)
                assert p.low <= value <= p.high, (node, name, value)


def test_choices_are_in_the_descriptions_and_the_defaults_are_among_them():
    for p in scan_params.PARAMS:
        if p.choices:
            assert p.default in p.choices, p.name
            assert all(c in SPECS[p.name].description for c in p.choices), p.name


def test_one_row_type_serves_every_table():
    """The scan's, the injection's and the nodes' own rows are NodeParam, the same objects in
    SPECS, each by its own name; SPECS is a plain table (not extended after its definition)."""
    from piezo_scanner.core.node_param import NodeParam
    from piezo_scanner.instrument import injection

    assert all(isinstance(p, NodeParam) and SPECS[name] is p for name, p in SPECS.items())
    for p in scan_params.PARAMS + injection.PARAMS:
        assert SPECS[p.name] is p, p.name
    assert all(p.default is not None for p in scan_params.PARAMS + injection.PARAMS)
    with pytest.raises(dataclasses.FrozenInstanceError):
        SPECS["timeout_s"].low = 0.0
    assert SPECS["timeout_s"].read_only is False and SPECS["drive"].read_only is True


def test_the_node_table():
    assert set(NODE_PARAMS) == set(NODE_OVERRIDES) == set(NODES)
    for node, t in NODES.items():
        # a node takes as an override only what it declares
        for name in t["overrides"]:
            assert takes(name, t["declares"]), (node, name)
    # every parameter `run` passes reaches a node that declares it (max_samples: the plant ends by
    # the reference)
    ov = overrides(ScanSpec(), 5000, RATE_HZ)
    for name in ov:
        if name != "max_samples":
            assert any(takes(name, NODE_OVERRIDES[n]) for n in NODES), name
    # the settable ones are what the nodes' parameter callbacks let through
    assert {p.name for p in scan_params.PARAMS if not read_only(p.name)} == set(
        scan_params.SETTABLE
    )
    assert "use_sim_time" in OTHER_NODE_PARAMS and "output" in OTHER_NODE_PARAMS


def test_refusals_name_the_generators_parameters_in_full():
    from piezo_scanner.scan.params import with_full_names

    assert with_full_names("parameter 'amplitude': 1e9 (accepted: ...)").startswith(
        "parameter 'scan.amplitude'"
    )
    assert "parameter 'scan.frequency_hz'" in with_full_names("parameter 'frequency': 7 Hz")
    assert "parameter 'scan.duration_s'" in with_full_names("x; parameter 'duration': -1")
    assert with_full_names("parameter 'method': 'x'") == "parameter 'method': 'x'"  # not a scan one


def test_what_may_change_while_the_loop_runs_is_what_docs_parameters_md_says():
    """Every parameter of the loop's nodes that a node lets through while the loop runs is a row
    'yes' of docs/parameters.md's table, and every other one a row 'no': a parameter made settable
    (one that could stop or cut the loop from outside: max_samples, clock_every and their kin)
    must be argued for there first."""
    import os
    import re

    from piezo_scanner.ros.parameters import package_defaults, settable

    doc = os.path.join(os.path.dirname(os.path.dirname(__file__)), "docs", "parameters.md")
    with open(doc, encoding="utf-8") as fh:
        text = fh.read().split("## The table", 1)[1].split("\n## ", 1)[0]
    yes, no = set(), set()
    for line in text.splitlines():
        cells = [c.strip() for c in line.split("|")[1:-1]]
        if len(cells) < 3 or not cells[0].startswith("`"):
            continue
        names = set(re.findall(r"`([^`]+)`", cells[0]))
        (yes if cells[2].startswith("yes") else no).update(names)
    names = set(package_defaults())

    def documented(name: str, rows: set) -> bool:
        return any(name == r or (r.endswith("*") and name.startswith(r[:-1])) for r in rows)

    run_time = settable(names)
    assert run_time == {n for n in names if documented(n, yes)}, run_time
    assert all(documented(n, no) for n in names - run_time), sorted(
        n for n in names - run_time if not documented(n, no)
    )
