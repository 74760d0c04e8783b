"""
ROS parameters of the node, derived from the dataclass schema in :mod:`vdna_pr_ros.config`.

Every field of the ``node``, ``backbone``, ``vdna``, ``descriptor`` and ``verify`` sections
becomes the parameter ``section.field`` with the dataclass default, the field's ``#:`` doc
comment as its description, and the range / choices / read-only flag of :data:`RULES`. The
same schema reads YAML files (``load_config``) and CLI options, so a value means the same
thing everywhere.
Validation on set (:func:`check_changes`) returns the reason of a rejection.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import difflib
import functools
import inspect
import math
import re
from typing import Any, Iterable

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType)
from rclpy.exceptions import (
    InvalidParameterTypeException, InvalidParameterValueException, ParameterException)
from rclpy.node import Node
from rclpy.parameter import Parameter

from vdna_pr_ros.backbones import BACKBONE_KINDS
from vdna_pr_ros.config import (
    BackboneConfig, Config, DescriptorConfig, MatchingConfig, NodeConfig, VdnaConfig,
    VerifyConfig)
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.search import KINDS as INDEX_KINDS
from vdna_pr_ros.maps.store import parse_uri
from vdna_pr_ros.matching.stream import check_matching

#: The config sections exposed as parameters, in declaration order.
SECTIONS: dict[str, type] = {'node': NodeConfig, 'backbone': BackboneConfig,
                             'vdna': VdnaConfig, 'descriptor': DescriptorConfig,
                             'matching': MatchingConfig, 'verify': VerifyConfig}


@dataclass(frozen=True)
class Rule:
    """Constraints of one parameter beyond its type."""

    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    #: Read-only parameters need a restart (they shape the model, the map or the topics).
    read_only: bool = False


RULES: dict[str, Rule] = {
    'node.image_topic': Rule(read_only=True),
    'node.image_transport': Rule(choices=('raw', 'compressed'), read_only=True),
    'node.qos': Rule(choices=('best_available', 'sensor_data', 'reliable'), read_only=True),
    'node.map_path': Rule(read_only=True),
    'node.map_frame': Rule(),
    'node.top_k': Rule(1, 1000),
    'node.accept_distance': Rule(0.0, 1e9),
    'node.min_stamp_gap': Rule(0.0, 3600.0),
    'node.max_frame_gap': Rule(0.0, 3600.0),
    'node.online': Rule(),
    'node.add_every': Rule(1, 1_000_000),
    'node.add_every_metres': Rule(0.0, 1e6),
    'node.odom_topic': Rule(read_only=True),
    'node.exclude_recent_s': Rule(0.0, 1e9),
    'node.exclude_recent_entries': Rule(0, 1_000_000_000),
    'node.save_map_on_shutdown': Rule(),
    'node.overwrite_map': Rule(),
    'node.publish_match_image': Rule(),
    'node.diagnostics_period': Rule(0.01, 3600.0),
    'node.max_image_pixels': Rule(1, 1_000_000_000),
    'node.index': Rule(choices=INDEX_KINDS, read_only=True),
    'node.index_approx_above': Rule(2, 1_000_000_000, read_only=True),
    'node.incremental_window': Rule(read_only=True),
    'node.pipeline_threads': Rule(1, 2, read_only=True),
    'node.map_store': Rule(read_only=True),
    'node.robot_id': Rule(read_only=True),
    'node.session_id': Rule(read_only=True),
    'node.store_other_robots_only': Rule(),
    'backbone.kind': Rule(choices=tuple(sorted(BACKBONE_KINDS)), read_only=True),
    'backbone.weights': Rule(read_only=True),
    'backbone.arch': Rule(choices=('vits14', 'vitb14', 'vitl14', 'vitg14'), read_only=True),
    'backbone.layers': Rule(read_only=True),
    'backbone.image_size': Rule(8, 4096, read_only=True),
    'backbone.batch_size': Rule(1, 1024, read_only=True),
    'backbone.threads': Rule(0, 1024, read_only=True),
    'vdna.bins': Rule(2, 100_000, read_only=True),
    'vdna.seq_len': Rule(1, 10_000, read_only=True),
    'vdna.range_scale': Rule(1.0, 100.0, read_only=True),
    'vdna.calibration': Rule(read_only=True),
    'descriptor.method': Rule(read_only=True),
    'descriptor.checkpoint': Rule(read_only=True),
    'descriptor.selection': Rule(read_only=True),
    'descriptor.quantiles': Rule(1, 10_000, read_only=True),
    'matching.normalisation': Rule(read_only=True),
    # the node estimates query statistics causally; whole-traverse statistics are offline only
    'matching.query_stats': Rule(choices=('causal',), read_only=True),
    'matching.warmup': Rule(0, 1_000_000, read_only=True),
    'matching.memory': Rule(0, 1_000_000_000, read_only=True),
    'matching.sequence_length': Rule(1, 1000, read_only=True),
    'matching.speed_min': Rule(0.01, 100.0, read_only=True),
    'matching.speed_max': Rule(0.01, 100.0, read_only=True),
    'matching.speed_steps': Rule(1, 100, read_only=True),
    'matching.shortlist': Rule(1, 10_000, read_only=True),
    'matching.accept_score': Rule(0.0, 1.0),
    'matching.accept_ratio': Rule(-1.0, 1.0),
    'matching.neighbourhood': Rule(0, 1_000_000, read_only=True),
    'matching.agree_k': Rule(1, 1000, read_only=True),
    'matching.agree_m': Rule(1, 1000, read_only=True),
    'verify.enabled': Rule(read_only=True),
    'verify.features': Rule(choices=('orb', 'sift', 'none'), read_only=True),
    'verify.max_features': Rule(8, 100_000, read_only=True),
    'verify.max_side': Rule(32, 16384, read_only=True),
    'verify.min_side': Rule(1, 16384, read_only=True),
    'verify.ratio': Rule(0.0, 1.0),
    'verify.mutual': Rule(),
    'verify.ransac_px': Rule(0.01, 100.0),
    'verify.ransac_iters': Rule(1, 1_000_000),
    'verify.min_inliers': Rule(8, 100_000),
    'verify.top_k': Rule(0, 1000),
    'verify.window_pairs': Rule(0, 10_000),
    'verify.budget_ms': Rule(0.0, 1e6),
    'verify.rerank': Rule(),
    'verify.fx': Rule(0.0, 1e6),
    'verify.fy': Rule(0.0, 1e6),
    'verify.cx': Rule(0.0, 1e6),
    'verify.cy': Rule(0.0, 1e6),
    'verify.camera_info_topic': Rule(read_only=True),
}

_PTYPES = {bool: ParameterType.PARAMETER_BOOL, int: ParameterType.PARAMETER_INTEGER,
           float: ParameterType.PARAMETER_DOUBLE, str: ParameterType.PARAMETER_STRING,
           list: ParameterType.PARAMETER_STRING_ARRAY}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: name, default, Python type and description."""

    name: str
    default: Any
    pytype: type
    description: str
    rule: Rule

    def descriptor(self) -> ParameterDescriptor:
        """Return the ROS ParameterDescriptor: type, description, range, read-only flag."""
        desc = ParameterDescriptor(name=self.name, type=_PTYPES[self.pytype],
                                   description=self.description, read_only=self.rule.read_only)
        if self.rule.choices:
            desc.additional_constraints = f'one of: {", ".join(self.rule.choices)}'
        if self.rule.lo is not None and self.pytype is int:
            desc.integer_range = [IntegerRange(from_value=int(self.rule.lo),
                                               to_value=int(self.rule.hi), step=0)]
        elif self.rule.lo is not None and self.pytype is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(self.rule.lo), to_value=float(self.rule.hi), step=0.0)]
        return desc


def field_docs(cls: type) -> dict[str, str]:
    """Return ``{field: text}`` from the ``#:`` comments above a dataclass's fields."""
    docs, pending = {}, []
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith('#:'):
            pending.append(stripped[2:].strip())
            continue
        match = re.match(r'(\w+)\s*:', stripped)
        if match and pending:
            docs[match.group(1)] = ' '.join(pending).replace('``', '')
        if not stripped.startswith('#'):
            pending = []
    return docs


def parameter_specs() -> list[ParamSpec]:
    """Every node parameter, in schema order."""
    specs = []
    for section, cls in SECTIONS.items():
        docs = field_docs(cls)
        defaults = cls()
        for f in dataclasses.fields(cls):
            name = f'{section}.{f.name}'
            default = getattr(defaults, f.name)
            if name not in RULES:
                raise ConfigError(
                    f'parameter {name!r} has no entry in vdna_pr_ros.ros.params.RULES')
            specs.append(ParamSpec(name, default, type(default), docs.get(f.name, ''),
                                   RULES[name]))
    return specs


@functools.lru_cache(maxsize=1)
def names() -> frozenset[str]:
    """Names of every node parameter of the schema."""
    return frozenset(spec.name for spec in parameter_specs())


def unknown_text(name: str) -> str:
    """Why ``name`` is refused, with the closest parameter names."""
    close = difflib.get_close_matches(name, sorted(names()), n=3, cutoff=0.6)
    hint = f'; did you mean {", ".join(close)}?' if close else \
        '; see config/vpr_node.yaml for the list'
    return f'{name!r} is not a parameter of this node{hint}'


def unknown_overrides(node: Node) -> list[str]:
    """Names given with ``-p`` / ``--params-file`` for this node that it does not declare."""
    overrides = getattr(node, '_parameter_overrides', {}) or {}
    return sorted(name for name in overrides if not node.has_parameter(name))


def _check_value(spec: ParamSpec, value: Any) -> str | None:
    """Return why ``value`` is not acceptable for ``spec``, or None."""
    if spec.pytype is list:
        if not all(isinstance(v, str) and v for v in value):
            return f'{spec.name}: expected a list of non-empty strings, got {value!r}'
        return None
    if spec.pytype is float and not math.isfinite(value):
        return f'{spec.name}: expected a finite number, got {value!r}'
    rule = spec.rule
    if rule.choices and value not in rule.choices:
        return f'{spec.name}: {value!r} is not one of {list(rule.choices)}'
    if rule.lo is not None and not rule.lo <= value <= rule.hi:
        return f'{spec.name}: {value!r} is outside [{rule.lo}, {rule.hi}]'
    if spec.name.endswith('_topic') and value and not re.fullmatch(r'[~/]?[A-Za-z0-9_/]+', value):
        return f'{spec.name}: {value!r} is not a valid topic name'
    if spec.name == 'node.map_store' and value:
        try:
            parse_uri(value)
        except ConfigError as err:
            return f'{spec.name}: {err}'
    return None


def _cross_check(cfg: Config) -> str | None:
    if cfg.descriptor.quantiles > cfg.vdna.bins:
        return (f'descriptor.quantiles {cfg.descriptor.quantiles!r} exceeds vdna.bins '
                f'{cfg.vdna.bins!r}')
    if cfg.node.add_every_metres > 0 and not cfg.node.odom_topic:
        return (f'node.add_every_metres {cfg.node.add_every_metres!r} needs node.odom_topic '
                '(a nav_msgs/Odometry topic)')
    try:
        check_matching(cfg.matching)
    except ConfigError as err:
        return str(err)
    return None


def _python_value(spec: ParamSpec, param: Parameter) -> Any:
    value = param.value
    if param.type_ == Parameter.Type.NOT_SET:
        return spec.default
    if spec.pytype is list:
        return list(value)
    return value


def config_from_values(values: dict[str, Any], base: Config | None = None) -> Config:
    """Return ``base`` (default: a default Config) with ``{'section.field': value}`` applied."""
    base = base or Config()
    sections = {name: dataclasses.asdict(getattr(base, name)) for name in SECTIONS}
    for name, value in values.items():
        section, _, key = name.partition('.')
        sections[section][key] = value
    return dataclasses.replace(base, **{name: SECTIONS[name](**fields)
                                        for name, fields in sections.items()})


def check_changes(changes: dict[str, Any], current: Config) -> str | None:
    """Return the reason ``{'section.field': value}`` is rejected against ``current``, or None."""
    specs = {s.name: s for s in parameter_specs()}
    for name, value in changes.items():
        spec = specs.get(name)
        if spec is None:
            return unknown_text(name)
        reason = _check_value(spec, value)
        if reason:
            return reason
    return _cross_check(config_from_values(changes, current))


def declare(node: Node) -> Config:
    """
    Declare every parameter on ``node`` and return the resulting :class:`Config`.

    Overrides of the wrong type or out of range (``--ros-args -p`` / ``--params-file``)
    raise :class:`ConfigError` naming the parameter and what it expects.
    """
    values = {}
    for spec in parameter_specs():
        default = Parameter.Type.STRING_ARRAY if spec.pytype is list else spec.default
        try:
            param = node.declare_parameter(spec.name, default, spec.descriptor())
        except (InvalidParameterTypeException, InvalidParameterValueException,
                ParameterException) as err:
            raise ConfigError(f'parameter {spec.name}: {err} (expected {spec.pytype.__name__}'
                              f'{_range_text(spec.rule)}; {spec.description})') from None
        values[spec.name] = _python_value(spec, param)
    reason = check_changes(values, Config())
    if reason:
        raise ConfigError(f'invalid parameter: {reason}')
    return config_from_values(values)


def _range_text(rule: Rule) -> str:
    if rule.choices:
        return f' in {list(rule.choices)}'
    if rule.lo is not None:
        return f' in [{rule.lo}, {rule.hi}]'
    return ''


def changes_from(params: Iterable[Parameter]) -> dict[str, Any]:
    """``{name: python value}`` of a batch of parameters being set."""
    specs = {s.name: s for s in parameter_specs()}
    out = {}
    for param in params:
        spec = specs.get(param.name)
        out[param.name] = _python_value(spec, param) if spec else param.value
    return out


def params_yaml() -> str:
    """Render every parameter with its default and description as a ROS params file."""
    lines = ['# Parameters of vpr_node (vdna_pr_ros). Generated from vdna_pr_ros/config.py by',
             '# vdna_pr_ros.ros.params.params_yaml(); load with',
             '#   ros2 run vdna_pr_ros vpr_node --ros-args --params-file config/vpr_node.yaml',
             '# [ro] = read-only: set it at start-up, a change needs a restart.',
             '/**:', '  ros__parameters:']
    section = None
    for spec in parameter_specs():
        sec, _, key = spec.name.partition('.')
        if sec != section:
            lines.append(f'    {sec}:')
            section = sec
        notes = [spec.description.rstrip('.') + '.']
        if spec.rule.choices:
            notes.append(f'One of: {", ".join(spec.rule.choices)}.')
        elif spec.rule.lo is not None:
            notes.append(f'Range [{_num(spec.rule.lo)}, {_num(spec.rule.hi)}].')
        if spec.rule.read_only:
            notes.append('[ro]')
        lines.extend(_comment(' '.join(notes)))
        lines.append(f'      {key}: {_yaml_value(spec.default)}')
    return '\n'.join(lines) + '\n'


def _num(value: float) -> str:
    return f'{value:g}'


def _comment(text: str, width: int = 84) -> list[str]:
    out, line = [], ''
    for word in text.split():
        if line and len(line) + 1 + len(word) > width:
            out.append(f'      # {line}')
            line = word
        else:
            line = f'{line} {word}'.strip()
    return out + [f'      # {line}']


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return "''" if not value else f"'{value}'"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return '[' + ', '.join(f"'{v}'" for v in value) + ']'
    return str(value)
