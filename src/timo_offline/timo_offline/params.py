"""How a ROS 2 Jazzy node reads its parameters, for code that reads the same files without ROS.

A scenario file is a ``--params-file`` and ``timo ... --set section.name=value`` becomes the
node's ``-p name:=value``; the nodes read both through rcl's YAML parser and rclpy's
parameter declarations.  This module applies the same rules, measured against rcl of
``ros-jazzy-rclpy`` 7.1.6 (``tests/test_scenario_rules.py`` checks them against the real
nodes), so that :mod:`timo_offline.scenario` accepts exactly what the nodes accept and refuses
the rest with the nodes' own reason.

**rcl's typing of a YAML scalar** (``rcl_yaml_param_parser``, ``get_value``): a quoted scalar
(``'50'``, ``"50"``) or one tagged ``!!str`` is a string.  Otherwise, in this order:

* a bool if it is one of ``y Y yes Yes YES true True TRUE on On ON`` (true) or
  ``n N no No NO false False FALSE off Off OFF`` (false); anything else (``maybe``, ``1``) is
  not a bool;
* an integer if C ``strtol(text, 0)`` reads all of it without overflow: ``3``, ``-5``,
  ``+5``, ``0x10`` (16), ``010`` (octal 8); not ``1_000``, ``0b101``, ``0o17`` (strings);
* a double if C ``strtod`` reads all of it without overflow or underflow, or it is one of
  YAML's ``.nan .NaN .NAN`` and ``[+-].inf .Inf .INF``: ``3.0``, ``5.``, ``.5``, ``5e-4``,
  ``1E3``, ``nan``, ``inf``, ``0x1p3``, ``99999999999999999999`` (too long for an integer);
  not ``1e999`` or ``1e-400`` (out of range: strings);
* else a string (``maybe``, ``null``, ``~``, ``5.0.0``).

Other tags (``!!float 5``) are ignored.  A sequence of scalars is an array whose items must
all have one type (``[1.0, 2]`` is an error); an empty sequence or mapping leaves the
parameter without a value (NOT_SET); a mapping is a parameter namespace (``a: {b: 1}`` sets
``a.b``); an empty plain value (``a:``) and YAML aliases are errors.  Sections are read in file
order, a later one overriding an earlier (``/**``, ``/**/node``, ``/node``, ``node``), and
``-p`` overrides the file.

**rclpy's checks at declaration** (``Node.declare_parameter(s)``): a parameter is declared
with the type of its default (``2.0``: DOUBLE, ``20``: INTEGER, ``False``: BOOL, ``'paper'``:
STRING, ``[1.0, 1.0]``: DOUBLE_ARRAY) unless it has dynamic typing.  A value of another type
is refused (:class:`rclpy.exceptions.InvalidParameterTypeException`: an integer is *not*
taken for a double, ``tip_mass: 3`` is refused); a value without a type (NOT_SET) is taken;
a DOUBLE or INTEGER outside the descriptor's range is refused
(:class:`rclpy.exceptions.InvalidParameterValueException`; the range's ends are inside, a
double within a relative 1e-6 of an end counts as that end, so ``inf`` is inside
``[0, inf]``).  The messages of :func:`refusal` are those exceptions' texts.
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import yaml

ROS_PARAMETERS = 'ros__parameters'

BOOL, INTEGER, DOUBLE, STRING = 'BOOL', 'INTEGER', 'DOUBLE', 'STRING'
BOOL_ARRAY, INTEGER_ARRAY, DOUBLE_ARRAY, STRING_ARRAY, BYTE_ARRAY = (
    'BOOL_ARRAY', 'INTEGER_ARRAY', 'DOUBLE_ARRAY', 'STRING_ARRAY', 'BYTE_ARRAY')
NOT_SET = 'NOT_SET'

_TRUE = frozenset('Y y yes Yes YES true True TRUE on On ON'.split())
_FALSE = frozenset('N n no No NO false False FALSE off Off OFF'.split())
_SPECIAL_FLOATS = frozenset('.nan .NaN .NAN .inf .Inf .INF +.inf +.Inf +.INF -.inf -.Inf -.INF'
                            .split())
_STR_TAG = 'tag:yaml.org,2002:str'
#: rclpy's Node.PARAM_REL_TOL: a double this close to a range end counts as the end.
PARAM_REL_TOL = 1e-6


class ScenarioError(ValueError):
    """A scenario file, a ``--set`` value or a parameter value that the twin refuses.

    The message says where (file and line, or the ``--set`` text), which parameter, and why;
    ``timo`` prints it as one line and exits with :attr:`exit_code`.  :attr:`reason` is the
    why alone: for a parameter value, the text the node itself gives (rclpy's exception, or
    the core's ValueError), without the place and without a hint.
    """

    exit_code = 2

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        self.reason = message if reason is None else reason


# --- scalars: rcl's get_value --------------------------------------------------------------

def _libc() -> ctypes.CDLL:
    name = ctypes.util.find_library('c')
    lib = ctypes.CDLL(name, use_errno=True) if name else ctypes.CDLL(None, use_errno=True)
    char_p = ctypes.POINTER(ctypes.c_char)
    lib.strtol.restype = ctypes.c_long
    lib.strtol.argtypes = [char_p, ctypes.POINTER(char_p), ctypes.c_int]
    lib.strtod.restype = ctypes.c_double
    lib.strtod.argtypes = [char_p, ctypes.POINTER(char_p)]
    return lib


_LIBC = _libc()


def _c_parse(function: str, text: str) -> int | float | None:
    """C ``strtol(text, &end, 0)`` / ``strtod(text, &end)`` as rcl calls them: the value if
    the whole (non-empty) text was read and errno stayed 0, else None."""
    raw = text.encode()
    if not raw or b'\x00' in raw:
        return None
    buffer = ctypes.create_string_buffer(raw)
    end = ctypes.POINTER(ctypes.c_char)()
    ctypes.set_errno(0)
    if function == 'strtol':
        value = _LIBC.strtol(buffer, ctypes.byref(end), 0)
    else:
        value = _LIBC.strtod(buffer, ctypes.byref(end))
    errno = ctypes.get_errno()
    used = ctypes.addressof(end.contents) - ctypes.addressof(buffer)
    if errno != 0 or used != len(raw):
        return None
    return value


def scalar_value(text: str, quoted: bool = False) -> bool | int | float | str:
    """The value rcl gives a YAML scalar (see the module docstring).

    :param text: the scalar's text as the YAML parser delivers it.
    :param quoted: single- or double-quoted, or tagged ``!!str``: always a string.
    """
    if quoted:
        return text
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    integer = _c_parse('strtol', text)
    if integer is not None:
        return int(integer)
    if text in _SPECIAL_FLOATS:
        value = math.nan if 'nan' in text.lower() else math.inf
        return -value if text.startswith('-') else value
    double = _c_parse('strtod', text)
    if double is not None:
        return float(double)
    return text


def type_of(value: Any) -> str:
    """rclpy's ``Parameter.Type.from_parameter_value(value).name`` (None: NOT_SET)."""
    if value is None:
        return NOT_SET
    for kind, name in ((bool, BOOL), (int, INTEGER), (float, DOUBLE), (str, STRING)):
        if isinstance(value, kind):
            return name
    if isinstance(value, (list, tuple)):
        if not value:                   # rclpy: all() of nothing is true for bytes first
            return BYTE_ARRAY
        for kind, name in ((bool, BOOL_ARRAY), (int, INTEGER_ARRAY), (float, DOUBLE_ARRAY),
                           (str, STRING_ARRAY)):
            if all(isinstance(v, kind) for v in value):
                return name
    raise TypeError(f'not a parameter value: {value!r}')


# --- documents: rcl's parser ---------------------------------------------------------------

def _line(node: yaml.Node) -> int:
    return node.start_mark.line + 1


def _is_quoted(node: yaml.ScalarNode) -> bool:
    """Single- or double-quoted, or tagged ``!!str`` (rcl reads these as strings)."""
    return node.style in ("'", '"') or (
        getattr(node, 'explicit_tag', False) and node.tag == _STR_TAG)


class _Composer(yaml.SafeLoader):
    """PyYAML's composer, remembering which scalars carry an explicit tag and refusing
    aliases (rcl: "Will not support aliasing")."""

    def compose_node(self, parent, index):  # noqa: ANN001, ANN201 - PyYAML's signature
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise _RclError(f'Will not support aliasing at line {event.start_mark.line + 1}')
        return super().compose_node(parent, index)

    def compose_scalar_node(self, anchor):  # noqa: ANN001, ANN201
        event = self.peek_event()
        node = super().compose_scalar_node(anchor)
        node.explicit_tag = event.tag not in (None, '!')
        return node


class _RclError(Exception):
    """A document rcl's parser refuses (the text is rcl's message)."""


def _sequence(node: yaml.SequenceNode) -> list | None:
    values: list = []
    first_type = None
    for item in node.value:
        if not isinstance(item, yaml.ScalarNode):
            raise _RclError(f'Sequences cannot be key at line {_line(item)}')
        value = _scalar(item)
        kind = type_of(value)
        if first_type is None:
            first_type = kind
        elif kind != first_type:
            rcl_name = {BOOL: 'bool', INTEGER: 'integer', DOUBLE: 'double',
                        STRING: 'string'}[kind]
            raise _RclError(f"Sequence should be of same type. Value type '{rcl_name}' do not "
                            f'belong at line_num {_line(item)}')
        values.append(value)
    return values or None


def _scalar(node: yaml.ScalarNode) -> bool | int | float | str:
    if node.value == '' and not _is_quoted(node):
        raise _RclError(f'No value at line {_line(node)}')
    return scalar_value(node.value, _is_quoted(node))


def _parameters(node: yaml.Node, prefix: str, out: dict[str, Any],
                lines: dict[str, int]) -> None:
    """Flatten a ``ros__parameters`` mapping into ``out`` (namespaces joined with '.')."""
    for key_node, value_node in node.value:
        if not isinstance(key_node, yaml.ScalarNode):
            raise _RclError(f'Sequences cannot be key at line {_line(key_node)}')
        name = prefix + key_node.value
        lines[name] = _line(key_node)
        if isinstance(value_node, yaml.MappingNode):
            if value_node.value:
                del lines[name]
                _parameters(value_node, name + '.', out, lines)
            else:
                out[name] = None
        elif isinstance(value_node, yaml.SequenceNode):
            out[name] = _sequence(value_node)
        else:
            out[name] = _scalar(value_node)


@dataclass(frozen=True)
class Section:
    """One node section of a params file: its key (``/**/timo_plant``), the parameters it
    sets (flattened names, rcl-typed values, None for NOT_SET), the line each is on and the
    line the section starts on."""

    key: str
    parameters: dict[str, Any]
    lines: dict[str, int]
    line: int


def parse_params_file(text: str, source: str) -> list[Section]:
    """The node sections of a params file, in file order, typed as rcl types them.

    :param text: the file's text.
    :param source: the file's name, for messages.
    :raises ScenarioError: not YAML, or a document rcl refuses; the message names ``source``
        and the line.
    """
    sections: list[Section] = []
    with _yaml_errors(source):
        loader = _Composer(text)
        try:
            while loader.check_node():
                root = loader.get_node()
                if root is None:
                    continue
                if not isinstance(root, yaml.MappingNode):
                    raise ScenarioError(
                        f'{source}: line {_line(root)}: a scenario file must be a mapping of '
                        f'node sections ("/**/timo_plant: {ROS_PARAMETERS}: ..."), not a '
                        f'{"list" if isinstance(root, yaml.SequenceNode) else "single value"}')
                for key_node, value_node in root.value:
                    sections.append(_section(key_node, value_node, source))
        finally:
            loader.dispose()
    return sections


@contextlib.contextmanager
def _yaml_errors(source: str) -> Iterator[None]:
    """A document rcl's parser or YAML refuses, as a ScenarioError naming ``source``."""
    try:
        yield
    except _RclError as error:
        raise ScenarioError(f'{source}: {error}') from None
    except yaml.YAMLError as error:
        raise ScenarioError(f'{source}: not valid YAML: {_yaml_problem(error)}') from None


def _section(key_node: yaml.Node, value_node: yaml.Node, source: str) -> Section:
    if not isinstance(key_node, yaml.ScalarNode):
        raise _RclError(f'Sequences cannot be key at line {_line(key_node)}')
    key = key_node.value
    if not isinstance(value_node, yaml.MappingNode) or not value_node.value:
        raise _RclError(f'Cannot have a value before {ROS_PARAMETERS} at line '
                        f'{_line(value_node)} (section {key!r} must hold {ROS_PARAMETERS}:)')
    parameters: dict[str, Any] = {}
    lines: dict[str, int] = {}
    for inner_key, inner_value in value_node.value:
        if not (isinstance(inner_key, yaml.ScalarNode) and inner_key.value == ROS_PARAMETERS):
            name = inner_key.value if isinstance(inner_key, yaml.ScalarNode) else '?'
            raise ScenarioError(f'{source}: line {_line(inner_key)}: section {key!r} may only '
                                f'hold {ROS_PARAMETERS!r}, found {name!r}')
        if isinstance(inner_value, yaml.MappingNode):
            _parameters(inner_value, '', parameters, lines)
        else:
            raise _RclError(f'Cannot have a value before {ROS_PARAMETERS} at line '
                            f'{_line(inner_value)} ({key}.{ROS_PARAMETERS} must be a mapping)')
    return Section(key, parameters, lines, _line(key_node))


class _TypedLoader(_Composer):
    """PyYAML's safe loader with every scalar typed as rcl types a parameter value (an empty
    plain scalar is None)."""

    def construct_object(self, node, deep=False):  # noqa: ANN001, ANN201 - PyYAML's signature
        if isinstance(node, yaml.ScalarNode):
            if node.value == '' and not _is_quoted(node):
                return None
            return scalar_value(node.value, _is_quoted(node))
        return super().construct_object(node, deep)


def load_typed(text: str, source: str) -> Any:
    """A YAML document (not a params file: any structure) whose scalars are typed as rcl types
    parameter values in a params file (``1e3`` a double, ``'3.0'`` a string, ``yes`` a bool):
    for files that hold parameter values, such as a sweep's grid.

    :raises ScenarioError: not YAML, or an alias, naming ``source`` and the line.
    """
    with _yaml_errors(source):
        loader = _TypedLoader(text)
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()


def _yaml_problem(error: yaml.YAMLError) -> str:
    mark = getattr(error, 'problem_mark', None) or getattr(error, 'context_mark', None)
    problem = getattr(error, 'problem', None) or str(error).splitlines()[0]
    where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark is not None else ''
    return f'{problem}{where}'


def parse_value(text: str, source: str) -> Any:
    """The value of ``-p name:=<text>`` as rcl reads it (``rcl_parse_yaml_value``): one
    scalar or a flow sequence of scalars; a mapping or an empty text is refused.

    :raises ScenarioError: naming ``source`` (the ``--set`` text).
    """
    if text.strip() == '':
        raise ScenarioError(f'{source}: no value after "=" (rcl refuses an empty -p value)')
    try:
        loader = _Composer(text)
        try:
            node = loader.get_single_node()
        finally:
            loader.dispose()
        if node is None:
            return None
        if isinstance(node, yaml.MappingNode):
            raise _RclError('a mapping is not a parameter value (rcl: Unknown YAML event)')
        if isinstance(node, yaml.SequenceNode):
            return _sequence(node)
        return _scalar(node)
    except _RclError as error:
        raise ScenarioError(f'{source}: {error}') from None
    except yaml.YAMLError as error:
        raise ScenarioError(f'{source}: not a valid value: {_yaml_problem(error)}') from None


# --- declarations: rclpy's checks ----------------------------------------------------------

@dataclass(frozen=True)
class Declaration:
    """What a node declares for one parameter: its type (that of its default; None with
    dynamic typing) and its descriptor's range ((from, to, step) or None)."""

    name: str
    type: str | None
    floating_point_range: tuple[float, float, float] | None = None
    integer_range: tuple[int, int, int] | None = None


def double(name: str, low: float | None = None, high: float | None = None) -> Declaration:
    return Declaration(name, DOUBLE, None if low is None else (low, high, 0.0))


def integer(name: str, low: int, high: int, step: int = 1) -> Declaration:
    return Declaration(name, INTEGER, integer_range=(low, high, step))


def boolean(name: str) -> Declaration:
    return Declaration(name, BOOL)


def string(name: str) -> Declaration:
    return Declaration(name, STRING)


def double_array(name: str) -> Declaration:
    return Declaration(name, DOUBLE_ARRAY)


def dynamic(name: str) -> Declaration:
    """A parameter declared with dynamic typing: any type is taken."""
    return Declaration(name, None)


def refusal(declaration: Declaration, value: Any) -> str | None:
    """Why rclpy refuses ``value`` for this parameter at declaration (its exception's text),
    or None if it takes it."""
    name = declaration.name
    kind = type_of(value)
    if kind == NOT_SET:
        return None
    if declaration.type is not None and kind != declaration.type:
        return (f"Trying to set parameter '{name}' to '{value}' of type '{kind}', expecting "
                f"type '{declaration.type}': {name}")
    reason = None
    if kind == INTEGER and declaration.integer_range:
        reason = _integer_range(name, value, *declaration.integer_range)
    elif kind == DOUBLE and declaration.floating_point_range:
        reason = _double_range(name, value, *declaration.floating_point_range)
    if reason is None:
        return None
    return f'Invalid parameter value ({value}) for parameter. Reason: {reason}: {name}'


def _integer_range(name: str, value: int, low: int, high: int, step: int) -> str | None:
    low, high = min(low, high), max(low, high)
    if value in (low, high):
        return None
    if not low < value < high:
        return f'Parameter {name} out of range. Min: {low}, Max: {high}, value: {value}'
    if step != 0 and (value - low) % step != 0:
        return (f'The parameter value for {name} is not a valid step. Min: {low}, max: {high}, '
                f'value: {value}, step: {step}')
    return None


def _double_range(name: str, value: float, low: float, high: float, step: float) -> str | None:
    low, high = min(low, high), max(low, high)
    if math.isclose(value, low, rel_tol=PARAM_REL_TOL) or math.isclose(
            value, high, rel_tol=PARAM_REL_TOL):
        return None
    if not low < value < high:
        return f'Parameter {name} out of range Min: {low}, Max: {high}, value: {value}'
    if step != 0.0:
        steps = round((value - low) / step)
        if not math.isclose(low + steps * step, value, rel_tol=PARAM_REL_TOL):
            return (f'The parameter value for {name} is not close enough to a valid step. '
                    f'Min: {low}, max: {high}, value: {value}, step: {step}')
    return None


def check_declared(declarations: Sequence[Declaration], values: Mapping[str, Any],
                   where: Mapping[str, str]) -> None:
    """rclpy's declaration checks, in the node's declaration order (its first refusal is
    what the node reports).

    :param where: for each name, where its value came from (file and line, or --set).
    :raises ScenarioError: ``<where>: <rclpy's message>``.
    """
    for declaration in declarations:
        if declaration.name in values:
            reason = refusal(declaration, values[declaration.name])
            if reason is not None:
                hint = ''
                if declaration.type == DOUBLE and type_of(values[declaration.name]) == INTEGER:
                    hint = (f' (a double needs a decimal point: '
                            f'{values[declaration.name]}.0)')
                raise ScenarioError(f'{where[declaration.name]}: {reason}{hint}', reason)


def uninitialized(name: str) -> str:
    """rclpy's ParameterUninitializedException text: what ``get_parameter`` raises for a
    parameter declared without a value (a NOT_SET override: ``[]``, ``{}``, a comment)."""
    return f"The parameter '{name}' is not initialized: {name}"


def names(declarations: Iterable[Declaration]) -> tuple[str, ...]:
    return tuple(d.name for d in declarations)
