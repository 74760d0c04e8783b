"""The one config schema: YAML loading, type checks, and every field in use."""

from __future__ import annotations

import dataclasses
from pathlib import Path
import re

import pytest

from vdna_pr_ros import config_yaml
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli.common import config_from_args, CONFIG_OPTIONS
from vdna_pr_ros.config import (Config, config_from_dict, config_to_dict, load_config,
                                NODE_SECTIONS)
from vdna_pr_ros.config_fields import field_help, schema_field, section_fields
from vdna_pr_ros.errors import ConfigError

PACKAGE = Path(__file__).resolve().parents[1] / 'vdna_pr_ros'


def test_yaml_sections_and_ros_layout(tmp_path):
    plain = tmp_path / 'plain.yaml'
    plain.write_text('vdna: {bins: 100, range_scale: 2}\ndescriptor: {method: gap}\n')
    cfg = load_config(plain)
    assert cfg.vdna.bins == 100 and cfg.vdna.range_scale == 2.0 and cfg.vdna.seq_len == 5
    assert cfg.descriptor.method == 'gap'
    ros = tmp_path / 'ros.yaml'
    ros.write_text('/**:\n  ros__parameters:\n    node: {top_k: 3}\n')
    assert load_config(ros).node.top_k == 3
    assert config_from_dict(config_to_dict(cfg)) == cfg
    assert load_config(None) == Config()


@pytest.mark.parametrize('text,message', [
    ('vdnaa: {bins: 3}', r"unknown config section\(s\) \['vdnaa'\]"),
    ('vdna: {binz: 3}', r"section 'vdna': unknown key\(s\) \['binz'\]; valid keys"),
    ('vdna: {bins: many}', r"vdna.bins: expected int, got 'many'"),
    ('vdna: {bins: true}', r'vdna.bins: expected int, got True'),
    ('vdna: [1, 2]', r"section 'vdna': expected a mapping"),
    ('maps: {index: flat}', r"section 'maps': unknown key\(s\) \['index'\]"),
    ('vdna: {bins: [1', 'is not valid YAML'),
])
def test_bad_yaml_is_one_clear_error(tmp_path, text, message):
    path = tmp_path / 'bad.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path)


def test_missing_config_file():
    with pytest.raises(ConfigError, match="config file '/no/such.yaml' does not exist"):
        load_config('/no/such.yaml')


def test_cli_options_are_derived_from_the_schema(tmp_path):
    path = tmp_path / 'c.yaml'
    path.write_text('vdna: {bins: 100}\nbackbone: {batch_size: 2}\n')
    args = eval_cli.parser().parse_args(['--config', str(path), '--bins', '7', '--quantiles',
                                         '3', '--backbone', 'tiny-random', '--layers', 'a, b'])
    cfg = config_from_args(args)
    assert (cfg.vdna.bins, cfg.descriptor.quantiles, cfg.backbone.batch_size) == (7, 3, 2)
    assert cfg.backbone.kind == 'tiny-random' and cfg.backbone.layers == ['a', 'b']
    for option in CONFIG_OPTIONS:
        assert option.field.text and option.field.text.split()[0] in _help_of(option.flag)
    with pytest.raises(SystemExit):
        eval_cli.parser().parse_args(['--bins', 'x'])
    with pytest.raises(SystemExit):  # the schema's choices
        eval_cli.parser().parse_args(['--arch', 'vitx14'])


def _help_of(flag: str) -> str:
    (action,) = [a for a in eval_cli.parser()._actions if flag in a.option_strings]
    return action.help


#: Every option the tools had when they were hand-written tables (issue 24): none may vanish.
OLD_FLAGS = (
    '--config', '--backbone', '--layers', '--arch', '--image-size', '--batch-size', '--threads',
    '--bins', '--seq-len', '--calibration', '--method', '--checkpoint', '--selection',
    '--quantiles', '--min-calibration-frames', '--normalisation', '--query-stats', '--warmup',
    '--sequence-length', '--speed-min', '--speed-max', '--speed-steps', '--shortlist',
    '--accept-score', '--accept-ratio', '--neighbourhood', '--agree-k', '--agree-m', '--plain',
    '--local-features', '--max-features', '--min-inliers', '--verify-top-k', '--window-pairs',
    '--intrinsics')


def test_generated_options_keep_every_old_name_and_set_their_field():
    parser = eval_cli.parser()
    flags = {flag for action in parser._actions for flag in action.option_strings}
    assert set(OLD_FLAGS) <= flags
    parser.format_help()  # a '%' in a schema comment would break argparse's formatting
    args = parser.parse_args(['--sequence-length', '7', '--speed-max', '2', '--verify-top-k',
                              '2', '--local-features', 'sift', '--window-pairs', '3'])
    cfg = eval_cli.apply_matching_options(args, config_from_args(args))
    eval_cli.verify_from_args(args, cfg)
    assert (cfg.matching.sequence_length, cfg.matching.speed_max) == (7, 2.0)
    assert (cfg.verify.top_k, cfg.verify.features, cfg.verify.window_pairs) == (2, 'sift', 3)
    assert cfg.node.top_k == Config().node.top_k
    assert eval_cli.MAP_OPTIONS['vdna.bins'] == '--bins'
    assert eval_cli.MAP_OPTIONS['backbone.weights'] == '--backbone'


def test_help_comes_from_the_schema_comments():
    help_text = field_help(type(Config().matching))
    # a field whose setting() spans lines, and its two-line comment
    assert help_text['query_stats'].startswith('Query statistics: causal (running estimate')
    assert 'studies only' in help_text['query_stats']
    assert field_help(type(Config().descriptor))['selection'].startswith('Neuron selection: all,')
    for section in NODE_SECTIONS:
        for f in section_fields(section):
            assert f.text and '``' not in f.text, f.key
    from vdna_pr_ros.cli import matching_options, train
    from vdna_pr_ros.cli.common import VERIFY_OPTIONS
    for option in CONFIG_OPTIONS + VERIFY_OPTIONS + matching_options.OPTIONS + train.OPTIONS:
        assert option.field.text, f'{option.flag}: {option.key} has no #: comment to show'


def test_schema_choices_match_the_code_that_implements_them():
    from vdna_pr_ros.backbones import BACKBONE_KINDS
    from vdna_pr_ros.maps.search import KINDS as INDEX_KINDS
    from vdna_pr_ros.matching.stream import QUERY_STATS
    from vdna_pr_ros.verification.features import KINDS as FEATURE_KINDS
    assert schema_field('backbone.kind').choices == tuple(sorted(BACKBONE_KINDS))
    assert schema_field('node.index').choices == INDEX_KINDS
    assert schema_field('matching.query_stats').choices == QUERY_STATS
    # the node estimates query statistics causally; whole-traverse statistics are offline only
    assert schema_field('matching.query_stats').node_choices == ('causal',)
    assert set(schema_field('verify.features').choices) == set(FEATURE_KINDS) | {'none'}


def test_vpr_node_yaml_is_generated_from_the_schema():
    committed = (PACKAGE.parent / 'config' / 'vpr_node.yaml').read_text()
    assert committed == config_yaml.render(), \
        'config/vpr_node.yaml is stale: python -m vdna_pr_ros.config_yaml > config/vpr_node.yaml'
    assert load_config(PACKAGE.parent / 'config' / 'vpr_node.yaml') == Config()


def test_every_schema_field_is_read_somewhere():
    """A field nobody reads is a lie in the config: each one must be used by the code."""
    source = '\n'.join(p.read_text() for p in PACKAGE.rglob('*.py')
                       if p.name != 'config.py')
    # Training with metric ground truth is not wired yet (cli/train.py refuses train.gt
    # metres); the train section belongs to the encoder work, so it is listed, not deleted.
    known = {'train.neg_metres'}
    unused = []
    for section in dataclasses.fields(Config):
        for f in dataclasses.fields(section.default_factory):
            read = re.search(rf'\.{f.name}\b', source) or re.search(rf"'{f.name}'", source)
            if not read and f'{section.name}.{f.name}' not in known:
                unused.append(f'{section.name}.{f.name}')
    assert unused == []
