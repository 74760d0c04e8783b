"""
ROS parameters of the node, derived from the dataclass schema in :mod:`vdna_pr_ros.config`.

Every field of the sections in ``config.NODE_SECTIONS`` becomes the parameter
``section.field`` with the dataclass default, the field's ``#:`` doc comment as its
description, its range and choices, and read-only unless the schema marks it dynamic
(:func:`vdna_pr_ros.config.setting`). The same schema reads YAML files (``load_config``) and
CLI options, so a value means the same thing everywhere; ``config/vpr_node.yaml`` is rendered
from it by :mod:`vdna_pr_ros.config_yaml`.
Validation on set (:func:`check_changes`) returns the reason of a rejection.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import difflib
import functools
import math
from pathlib import Path
import re
import sys
from typing import Any, Iterable

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType)
import rclpy
from rclpy.exceptions import (
    InvalidParameterTypeException, InvalidParameterValueException, ParameterException)
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.node import Node
from rclpy.parameter import Parameter

from vdna_pr_ros.config import Config, NODE_SECTIONS
from vdna_pr_ros.config_fields import SchemaField, section_fields, sections
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.store import parse_uri
from vdna_pr_ros.matching.stream import check_matching

#: The config sections exposed as parameters, in declaration order.
SECTIONS: dict[str, type] = {name: sections()[name] for name in NODE_SECTIONS}


@dataclass(frozen=True)
class Rule:
    """Constraints of one parameter beyond its type (from the schema's :func:`setting`)."""

    lo: float | None = None
    hi: float | None = None
    choices: tuple[str, ...] = ()
    #: Read-only parameters need a restart (they shape the model, the map or the topics).
    read_only: bool = False

    @classmethod
    def of(cls, f: SchemaField) -> 'Rule':
        """Return the node's rule of a schema field: range, node choices, dynamic or not."""
        return cls(f.lo, f.hi, f.node_choices, read_only=not f.dynamic)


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


@functools.lru_cache(maxsize=1)
def parameter_specs() -> tuple[ParamSpec, ...]:
    """Every node parameter, in schema order."""
    return tuple(ParamSpec(f.key, f.default, f.pytype, f.text, Rule.of(f))
                 for section in SECTIONS for f in section_fields(section))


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
        value = spec.default
    if spec.pytype is list:  # a copy: the specs (and their defaults) are shared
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


#: What rcl adds to its argument errors that tells a user nothing (placeholders, C sources).
_RCL_NOISE = re.compile(r'(\. )?Error: error not set|, at /\S+:\d+|failed to initialize rcl: ')


_EXPECTED_ARGS = ('expected -p SECTION.NAME:=VALUE (e.g. -p node.top_k:=5) and --params-file '
                  'naming a YAML file that exists')


def check_ros_args(argv: Iterable[str]) -> None:
    """
    Refuse the ``--ros-args`` mistakes rcl reports only in a log line plus RCLError.

    An empty or ``:=``-less ``-p`` rule, and a ``--params-file`` without a path or naming no
    file; rcl goes on to check everything else.
    """
    words, ros = iter(argv), False
    for word in words:
        if word in ('--ros-args', '--'):
            ros = word == '--ros-args'
        elif ros and word in ('-p', '--param'):
            rule = next(words, '')
            name, sep, value = rule.partition(':=')
            if not (name and sep and value):
                raise ConfigError(f'bad --ros-args: parameter rule {word} {rule!r} has no '
                                  f'NAME:=VALUE; {_EXPECTED_ARGS}')
        elif ros and word == '--params-file':
            path = next(words, '')
            if not path or not Path(path).is_file():
                what = f'{path!r} is not a file' if path else 'needs a path after it'
                raise ConfigError(f'bad --ros-args: --params-file {what}; {_EXPECTED_ARGS}')


def init_rclpy(args: list[str] | None = None, **kwargs: Any) -> None:
    """
    Call ``rclpy.init``; a malformed ``-p`` or a missing ``--params-file`` is a ConfigError.

    rcl parses ``--ros-args`` there and logs an error line, then raises RCLError with a
    traceback's worth of context; the common mistakes are caught first (one line, exit 2),
    anything else rcl refuses is cut down to its message.
    """
    check_ros_args(sys.argv if args is None else args)
    try:
        rclpy.init(args=args, **kwargs)
    except _rclpy.RCLError as err:
        text = _RCL_NOISE.sub('', str(err)).strip().rstrip('.')
        raise ConfigError(f'bad --ros-args: {text}; {_EXPECTED_ARGS}') from None
