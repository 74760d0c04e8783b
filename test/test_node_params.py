"""Node parameters: derived from the schema, documented in YAML, validated with reasons."""

from __future__ import annotations

import dataclasses

from node_support import (
    image_msgs, new_domain, REPO, route, run_node_until_exit, RunningNode, tiny_calibration,
    tiny_params)
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
import yaml

from vdna_pr_ros import config_yaml
from vdna_pr_ros.config import Config, load_config
from vdna_pr_ros.ros import params

YAML = REPO / 'config' / 'vpr_node.yaml'


def test_every_schema_field_is_a_described_parameter():
    specs = {s.name: s for s in params.parameter_specs()}
    expected = {f'{section}.{f.name}' for section, cls in params.SECTIONS.items()
                for f in dataclasses.fields(cls)}
    assert set(specs) == expected
    for spec in specs.values():
        assert spec.description, spec.name
        desc = spec.descriptor()
        assert desc.description == spec.description
        if spec.rule.lo is not None:
            assert desc.integer_range or desc.floating_point_range, spec.name


def test_yaml_is_current_and_loads_as_the_defaults():
    assert YAML.read_text() == config_yaml.render(), \
        'config/vpr_node.yaml is stale: python -m vdna_pr_ros.config_yaml > config/vpr_node.yaml'
    data = yaml.safe_load(YAML.read_text())
    assert list(data) == ['/**'] and 'ros__parameters' in data['/**']
    cfg = load_config(YAML)
    default = Config()
    for section in params.SECTIONS:
        assert getattr(cfg, section) == getattr(default, section)
    text = YAML.read_text()
    for spec in params.parameter_specs():
        assert spec.description.split()[0] in text


@pytest.mark.parametrize('changes, reason', [
    ({'node.top_k': 0}, r'node.top_k: 0 is outside \[1, 1000\]'),
    ({'node.qos': 'fast'},
     r"node.qos: 'fast' is not one of \['best_available', 'sensor_data', 'reliable'\]"),
    ({'node.accept_distance': float('nan')}, 'expected a finite number'),
    ({'node.add_every_metres': 2.0}, 'needs node.odom_topic'),
    ({'descriptor.quantiles': 600}, 'exceeds vdna.bins 500'),
    ({'node.image_topic': 'bad topic!'}, 'not a valid topic name'),
    ({'node.nope': 1}, "'node.nope' is not a parameter"),
])
def test_check_changes_gives_reasons(changes, reason):
    import re
    got = params.check_changes(changes, Config())
    assert got is not None and re.search(reason, got), got


def test_check_changes_accepts_valid_values():
    assert params.check_changes({'node.top_k': 3, 'node.online': True}, Config()) is None


def _set(client, name, value, ptype):
    request = SetParameters.Request()
    field = {ParameterType.PARAMETER_INTEGER: 'integer_value',
             ParameterType.PARAMETER_DOUBLE: 'double_value',
             ParameterType.PARAMETER_STRING: 'string_value',
             ParameterType.PARAMETER_BOOL: 'bool_value'}[ptype]
    pvalue = ParameterValue(type=ptype, **{field: value})
    request.parameters = [ParameterMsg(name=name, value=pvalue)]
    return client.call(SetParameters, '/vpr_node/set_parameters', request).results[0]


def test_live_parameters_validated_with_reasons(tmp_path, monkeypatch):
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=3))
    overrides = tiny_params(calib, online=True, exclude_recent_s=0.0, top_k=5)
    with RunningNode(tmp_path, monkeypatch, overrides, params_file=YAML) as node:
        cli = node.client
        P = ParameterType
        bad = _set(cli, 'node.top_k', 0, P.PARAMETER_INTEGER)
        assert not bad.successful and 'out of range' in bad.reason
        bad = _set(cli, 'node.add_every_metres', 2.0, P.PARAMETER_DOUBLE)
        assert not bad.successful and 'needs node.odom_topic' in bad.reason
        bad = _set(cli, 'node.qos', 'sensor_data', P.PARAMETER_STRING)
        assert not bad.successful and 'read-only' in bad.reason
        bad = _set(cli, 'node.top_k', 'three', P.PARAMETER_STRING)
        assert not bad.successful
        good = _set(cli, 'node.top_k', 2, P.PARAMETER_INTEGER)
        assert good.successful, good.reason
        got = cli.call(GetParameters, '/vpr_node/get_parameters',
                       GetParameters.Request(names=['node.top_k', 'backbone.kind']))
        assert [v.integer_value for v in got.values[:1]] == [2]
        assert got.values[1].string_value == 'tiny-random'
        described = cli.call(DescribeParameters, '/vpr_node/describe_parameters',
                             DescribeParameters.Request(names=['node.top_k', 'vdna.bins']))
        top_k, bins = described.descriptors
        assert top_k.integer_range[0].from_value == 1 and 'Candidates' in top_k.description
        assert bins.read_only
        cli.play(image_msgs(route(8)), rate_hz=10, lockstep_after=2)
        assert cli.wait_for_docs(6, timeout=30)
        assert max(len(d['candidates']) for d in cli.docs) == 2


@pytest.mark.parametrize('override, message', [
    ({'node.top_k': 'abc'}, 'parameter node.top_k'),
    ({'node.top_k': 0}, 'node.top_k'),
    ({'node.image_transport': 'h264'}, "'h264' is not one of"),
    ({'node.online': False}, 'node.map_path is empty and node.online is false'),
])
def test_bad_start_up_parameters_fail_fast(tmp_path, override, message):
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=3))
    overrides = {**tiny_params(calib, online=True), **override}
    rc, log = run_node_until_exit(overrides, new_domain(), tmp_path / 'node.log')
    assert rc == 2, log
    assert message in log
    assert 'Traceback' not in log
