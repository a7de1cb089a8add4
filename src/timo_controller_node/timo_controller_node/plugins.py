"""Controller plug-ins: write a control law once, run it offline, over ROS and in sweeps.

A plug-in is a plain Python class; nothing has to be imported to write one::

    class MyController:
        parameters = {'kp': 8.0, 'kd': 6.0}     # name -> default (float)

        def __init__(self, params, period):
            # params: dict name -> float (every declared name, validated); period: Tc, s
            self.kp, self.kd = params['kp'], params['kd']

        def step(self, t, measurement):
            # t: s, the measurement's stamp; measurement: 10 floats -> (u, γ1, γ2)
            theta, theta_rate = measurement[0], measurement[1]
            return 0.0, -self.kp * (theta - 1.0471975511965976) - self.kd * theta_rate, 0.0

Run it with ``timo sim --controller path/to/my.py:MyController`` (or ``timo twin``, ``timo
demo``, ``controller:`` in a scenario or sweep file); check it with ``timo controller check
path/to/my.py:MyController``.

The protocol
------------
``step(t, measurement) -> (u, γ1, γ2)`` (required)
    Called once per control period Tc, at t_k = k Tc (``t`` = the measurement's stamp, s).
    ``measurement`` is a fresh numpy float64 array of shape (10,) in
    ``timo_msgs_py.layout.MEASUREMENT_FIELDS`` order: θ, θ̇, ω(l), ω̇(l), ω'(l), ω̇'(l), φ(l),
    φ̇(l), φ'(l), φ̇'(l) (SI units; the plant's boundary measurement, through the sensor model
    when one is on).  Return 3 real numbers in ``COMMAND_FIELDS`` order: tip force u (N), hub
    torque γ1 (N m), tip torque γ2 (N m).  The command is held over the period (zero-order
    hold) and answers the measurement of the same stamp.
``parameters`` (optional class attribute, default none)
    A mapping name -> default.  A default is a float, or a dict
    ``{'default': 8.0, 'low': 0.0, 'high': 100.0, 'unit': 'N m/rad', 'description': '...'}``
    (``low``/``high`` inclusive bounds, default -inf/+inf).  Names are ROS parameter names
    (``[A-Za-z][A-Za-z0-9_]*``) and may not be one of :data:`RESERVED_NAMES`.  Every value
    given (scenario file, ``--set timo_controller.kp=...``, ``ros2 param set``, a sweep grid)
    must be a finite float within the bounds; a refused value names the rule and the running
    value is kept.  The parameters become the controller node's parameters, declared with
    their defaults, the description, unit and bounds shown by ``ros2 param describe``.
``__init__(params, period)``
    ``params``: a new dict holding every declared name (defaults filled in); ``period``: Tc,
    s.  A class without ``__init__`` arguments is not accepted: the signature is fixed.
``reset()`` (optional)
    Back to the initial state (the plant restarted at t = 0).  Without it a new instance is
    made with the same parameters.
``state() -> dict[str, float]`` (optional)
    Called after ``step``: the controller's internal signals for that sample.  The node
    publishes them on ``controller_state`` (names = the keys of the first call, in order) and
    the offline record keeps them (``controller_state``, ``controller_state_fields``).
    The names must stay the same from call to call.

A parameter change made while running (``ros2 param set``) builds a new instance at the next
reset of the plant; until then the running instance keeps its parameters (a law with state
cannot take a new gain halfway through in general).

A plug-in's instances must not share state (two instances run side by side in ``timo
compare`` and in the check), and a run must be deterministic: the same run twice gives the
same bits (``timo controller check`` tests both).

Compiled form (optional class attribute ``compiled``)
-----------------------------------------------------
For the compiled batch loop (sweeps, ``timo compare``), an object (a class or a module) with:

``step(t, y, x, p, u) -> None``
    a numba ``@njit`` function of exactly the signature :data:`COMPILED_STEP_SIGNATURE`:
    ``t`` float64 (s); ``y`` float64[::1] (10,) the measurement; ``x`` float64[::1] (n,) the
    controller's state vector, updated in place; ``p`` float64[::1] (m,) the parameter vector
    (read only); ``u`` float64[::1] (3,) the command, written in place.  It is called through a
    function pointer: one compiled batch loop serves every plug-in and stays in numba's
    on-disk cache.
``state_size(params) -> int``
    n (>= 0; use 1 for a stateless law if numba needs a non-empty array, it is not read).
``initial_state(params, period) -> float64[n]``
    x at t = 0 (what ``reset`` goes back to).
``parameter_vector(params, period) -> float64[m]``
    p, built once per run from the validated ``params`` (m >= 1).
``state_names`` (optional)
    A sequence of S <= n names: after each step the loop records ``x[:S]`` as the row's
    ``controller_state`` under those names (the compiled counterpart of ``state()``; they
    should be the same names and values, so that both loops give the same record).

The Python ``step`` stays required (the node and ``timo sim`` run it); the batch loop runs the
compiled one and both must give the same bits (``timo controller check`` compares them).
:class:`CompiledPlugin` gives a class a Python ``step``, ``reset`` and ``state`` made from its
compiled form, so a compiled plug-in need write its law only once.

Naming a controller (a *spec*)
------------------------------
* a short name of the entry-point group ``timo.controllers`` (:data:`ENTRY_POINT_GROUP`): the
  built-ins (``paper``, ...) are registered there by ``timo_controller_node``'s ``setup.py``,
  and any installed distribution can add its own
  (``[project.entry-points."timo.controllers"] mine = "my_pkg.mod:MyController"``);
* ``package.module:Class``;
* ``path/to/file.py:Class`` (a path ending in ``.py``; relative to the current directory).

:func:`load_controller` resolves a spec to the class and checks its shape;
:func:`parameter_specs` reads and checks its ``parameters``; :func:`validate_parameters`
checks values against them; :class:`Controller` is an instance with the checks around it.

Failures
--------
* a spec that does not load (module not found, syntax error, no such class, no ``step``,
  ``parameters`` not a mapping of floats, ...): :class:`PluginError`, a ``ValueError`` with
  ``exit_code`` 2 whose one line names the spec and the reason;
* ``step`` (``reset``, ``state``) raising, returning the wrong shape, or a command that is not
  finite: :class:`ControllerFault`, whose line names the spec, the stamp and the reason.  The
  offline loops stop (``timo sim`` exits :data:`FAULT_EXIT_CODE`; a sweep row ends ``failed``),
  the node publishes a zero command, goes to ERROR and stops the run (it stays up for a reset).

The paper's controller is the first plug-in, :class:`PaperController` (``paper``): the laws of
:mod:`timo_controller_node.core.laws`, with the same bits as before in every path.  It keeps
its own node parameters (the fields of ``ControllerGains``, arrays and a flag included), and a
non-finite command from it means the closed loop diverged (status 4), not a faulty plug-in.

This module imports no ROS: the offline loops, the CLI and the node shell all use it.
"""
from __future__ import annotations

import dataclasses
import difflib
import importlib
import importlib.metadata
import importlib.util
import inspect
import math
import re
import sys
import traceback
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_controller_node.core import compiled as _paper_compiled
from timo_controller_node.core.gains import ControllerGains
from timo_controller_node.core.laws import ControllerState, initial_state, update
from timo_msgs_py.layout import COMMAND_SIZE, MEASUREMENT_SIZE

__all__ = [
    'COMPILED_STEP_SIGNATURE', 'ENTRY_POINT_GROUP', 'FAULT_EXIT_CODE', 'RESERVED_NAMES',
    'CompiledPlugin', 'Controller', 'ControllerFault', 'PaperController', 'ParameterSpec',
    'PluginError', 'available_controllers', 'compiled_form', 'load_controller',
    'parameter_specs', 'validate_parameters',
]

#: The entry-point group that names controllers.
ENTRY_POINT_GROUP = 'timo.controllers'
#: The spec of the paper's controller (the default everywhere).
PAPER = 'paper'
#: Exit status of a run stopped by a faulty plug-in (``timo sim``, ``timo twin``, the node).
FAULT_EXIT_CODE = 6
#: Node parameters that a plug-in's parameter may not be named after.
RESERVED_NAMES: frozenset[str] = frozenset({
    'controller', 'control_period', 'start_subscribers', 'start_listeners', 'open_loop',
    'max_stamp_jump', 'cpu_affinity', 'use_sim_time', 'qos_overrides',
})
_NAME = re.compile(r'[A-Za-z][A-Za-z0-9_]*\Z')
_SPEC_KEYS = ('default', 'low', 'high', 'unit', 'description')


#: The numba signature of a compiled ``step``: void(float64, float64[::1] × 4).
COMPILED_STEP_SIGNATURE = 'void(float64, float64[::1], float64[::1], float64[::1], float64[::1])'


class PluginError(ValueError):
    """A controller spec that cannot be used: one line naming the spec and the reason."""

    exit_code = 2

    def __init__(self, spec: str, reason: str) -> None:
        self.spec = spec
        self.reason = ' '.join(str(reason).split())
        super().__init__(f'controller {spec!r}: {self.reason}')


class ControllerFault(RuntimeError):
    """A plug-in that misbehaved while running (raised, wrong shape, non-finite command).

    :ivar spec: the controller's spec.
    :ivar time: the stamp of the measurement it was answering, s (None outside ``step``).
    :ivar reason: what went wrong, one line (the exception's type and text, and where).
    """

    exit_code = FAULT_EXIT_CODE

    def __init__(self, spec: str, time: float | None, reason: str) -> None:
        self.spec = spec
        self.time = time
        self.reason = ' '.join(str(reason).split())
        when = '' if time is None else f' at t = {time:.6f} s'
        super().__init__(f'controller {spec!r} failed{when}: {self.reason}')


@dataclasses.dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter of a plug-in.

    :param name: the parameter (and node parameter) name.
    :param default: the value used when none is given (finite, within the bounds).
    :param low: inclusive lower bound (-inf: none).
    :param high: inclusive upper bound (+inf: none).
    :param unit: its unit, shown in the description.
    :param description: what it is.
    """

    name: str
    default: float
    low: float = -math.inf
    high: float = math.inf
    unit: str = ''
    description: str = ''

    @property
    def allowed(self) -> str:
        """The rule, in words: 'a finite float in [low, high]'."""
        if self.low == -math.inf and self.high == math.inf:
            return 'must be a finite float'
        return f'must be a finite float in [{self.low:g}, {self.high:g}]'

    def check(self, value: Any) -> float:
        """``value`` as a float if it is a finite real number within the bounds.

        :raises ValueError: naming the parameter, the value and the rule.
        """
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                             np.floating)):
            raise ValueError(f'{self.name} = {value!r} is refused: {self.allowed}')
        number = float(value)
        if not (math.isfinite(number) and self.low <= number <= self.high):
            raise ValueError(f'{self.name} = {value!r} is out of range: {self.allowed}')
        return number

    def text(self) -> str:
        """A one-line description with unit and range (for ``ros2 param describe``)."""
        parts = [self.description or self.name]
        if self.unit:
            parts.append(self.unit)
        parts.append(self.allowed.replace('must be ', ''))
        return '; '.join(parts)


# --- loading --------------------------------------------------------------------------------

def available_controllers() -> dict[str, str]:
    """Short name -> ``module:Class`` of every entry point in :data:`ENTRY_POINT_GROUP`."""
    return {ep.name: ep.value for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def _one_line_exception(error: BaseException) -> str:
    if isinstance(error, SyntaxError):
        where = f'{error.filename}:{error.lineno}' if error.filename else f'line {error.lineno}'
        return f'syntax error at {where}: {error.msg}'
    frames = traceback.extract_tb(error.__traceback__)
    where = ''
    for frame in reversed(frames):
        if 'importlib' not in frame.filename and frame.filename != __file__:
            where = f' ({frame.filename}:{frame.lineno})'
            break
    return f'{type(error).__name__}: {error}{where}'


def _import_file(spec: str, path_text: str) -> Any:
    path = Path(path_text).expanduser()
    if not path.is_file():
        raise PluginError(spec, f'no such file {str(path)!r}')
    name = f'timo_plugin_{abs(hash(str(path.resolve()))):x}_{path.stem}'
    module_spec = importlib.util.spec_from_file_location(name, path)
    if module_spec is None or module_spec.loader is None:
        raise PluginError(spec, f'{str(path)!r} cannot be imported as a Python module')
    module = importlib.util.module_from_spec(module_spec)
    # registered before running it, as import does (dataclasses, pickling and numba's cache
    # look the module up by name)
    sys.modules[name] = module
    try:
        module_spec.loader.exec_module(module)
    except BaseException as error:  # noqa: BLE001 - a user's file can raise anything
        sys.modules.pop(name, None)
        if isinstance(error, (KeyboardInterrupt, SystemExit)) and not isinstance(
                error, SystemExit):
            raise
        raise PluginError(spec, f'importing {str(path)!r} failed: '
                          f'{_one_line_exception(error)}') from None
    return module


def _import_module(spec: str, module_name: str) -> Any:
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name and (module_name == error.name
                           or module_name.startswith(error.name + '.')):
            raise PluginError(spec, f'module {module_name!r} not found '
                              f'(no module named {error.name!r})') from None
        raise PluginError(spec, f'importing {module_name!r} failed: '
                          f'{_one_line_exception(error)}') from None
    except Exception as error:  # noqa: BLE001 - a user's module can raise anything
        raise PluginError(spec, f'importing {module_name!r} failed: '
                          f'{_one_line_exception(error)}') from None


def _resolve(spec: str) -> Any:
    if not isinstance(spec, str) or not spec.strip():
        raise PluginError(str(spec), 'a controller is named by a short name, '
                          "'package.module:Class' or 'path/to/file.py:Class'")
    text = spec.strip()
    if ':' not in text:
        names = available_controllers()
        if text not in names:
            close = difflib.get_close_matches(text, sorted(names), n=1)
            hint = f' (did you mean {close[0]!r}?)' if close else ''
            known = ', '.join(sorted(names)) or 'none'
            raise PluginError(spec, f'no controller named {text!r} in the entry-point group '
                              f'{ENTRY_POINT_GROUP!r}{hint}; known: {known}; or name one as '
                              "'package.module:Class' or 'path/to/file.py:Class'")
        text = names[text]
        if ':' not in text:
            raise PluginError(spec, f'entry point {text!r} names a module, not a class')
    where, _, attribute = text.rpartition(':')
    if not where or not attribute:
        raise PluginError(spec, "expected 'package.module:Class' or 'path/to/file.py:Class'")
    if where.endswith('.py') or '/' in where or '\\' in where:
        module = _import_file(spec, where)
    else:
        module = _import_module(spec, where)
    target: Any = module
    for part in attribute.split('.'):
        try:
            target = getattr(target, part)
        except AttributeError:
            names = [n for n in dir(module) if not n.startswith('_')
                     and inspect.isclass(getattr(module, n, None))]
            close = difflib.get_close_matches(attribute, names, n=1)
            hint = f' (did you mean {close[0]!r}?)' if close else ''
            raise PluginError(spec, f'no class {attribute!r} in {where!r}{hint}') from None
    return target


_LOADED: dict[str, type] = {}


def load_controller(spec: str) -> type:
    """The controller class named by ``spec``, checked (see the module docstring).

    :param spec: a short name of :data:`ENTRY_POINT_GROUP`, ``package.module:Class`` or
        ``path/to/file.py:Class``.
    :return: the class (a file is imported once per process and spec).
    :raises PluginError: one line naming the spec and the reason.
    """
    if spec in _LOADED:
        return _LOADED[spec]
    if spec == PAPER:               # built in: it runs even where the metadata is missing
        return PaperController
    cls = _resolve(spec)
    if not inspect.isclass(cls):
        raise PluginError(spec, f'{cls!r} is not a class')
    step = getattr(cls, 'step', None)
    if step is None:
        raise PluginError(spec, f'class {cls.__name__} has no step(t, measurement) method')
    if not callable(step):
        raise PluginError(spec, f'{cls.__name__}.step is not a method')
    _check_arity(spec, cls, 'step', 2)
    for optional, count in (('reset', 0), ('state', 0)):
        if getattr(cls, optional, None) is not None:
            if not callable(getattr(cls, optional)):
                raise PluginError(spec, f'{cls.__name__}.{optional} is not a method')
            _check_arity(spec, cls, optional, count)
    parameter_specs(cls, spec)
    try:
        inspect.signature(cls).bind({}, 0.0)
    except TypeError:
        raise PluginError(spec, f'{cls.__name__}(params, period) cannot be called: its '
                          '__init__ must take (params, period)') from None
    except ValueError:
        pass                            # a signature numpy or C cannot tell: let it run
    if getattr(cls, 'compiled', None) is not None:
        _check_compiled_shape(spec, cls)
    _LOADED[spec] = cls
    return cls


def _check_arity(spec: str, cls: type, name: str, count: int) -> None:
    method = getattr(cls, name)
    try:
        signature = inspect.signature(method)
    except (TypeError, ValueError):
        return
    arguments = [None] * (count + 1)                # self first (looked up on the class)
    try:
        signature.bind(*arguments)
    except TypeError:
        wanted = {'step': 'step(self, t, measurement)', 'reset': 'reset(self)',
                  'state': 'state(self)'}[name]
        raise PluginError(spec, f'{cls.__name__}.{name}{signature} does not match '
                          f'{wanted}') from None


def _check_compiled_shape(spec: str, cls: type) -> None:
    form = cls.compiled
    for name in ('step', 'state_size', 'initial_state', 'parameter_vector'):
        if not callable(getattr(form, name, None)):
            raise PluginError(spec, f'{cls.__name__}.compiled has no {name}() (the compiled '
                              'form needs step, state_size, initial_state, parameter_vector)')
    step = form.step
    if not hasattr(step, 'py_func') or not hasattr(step, 'compile'):
        raise PluginError(spec, f'{cls.__name__}.compiled.step is not a numba @njit function')
    names = getattr(form, 'state_names', None)
    if names is not None and (isinstance(names, str)
                              or not all(isinstance(n, str) for n in names)):
        raise PluginError(spec, f'{cls.__name__}.compiled.state_names must be a sequence of '
                          'names')


# --- parameters -----------------------------------------------------------------------------

def _bound(spec: str, name: str, key: str, value: Any, fallback: float) -> float:
    if value is None:
        return fallback
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        raise PluginError(spec, f'parameter {name!r}: {key} = {value!r} is not a number')
    return float(value)


def parameter_specs(cls: type, spec: str | None = None) -> dict[str, ParameterSpec]:
    """The declared parameters of a plug-in class, checked.

    :raises PluginError: ``parameters`` is not a mapping of names to floats or to dicts of
        :data:`_SPEC_KEYS`, a name is not a ROS name or is reserved, a default is not finite
        or outside its bounds.
    """
    spec = spec or f'{cls.__module__}:{cls.__qualname__}'
    declared = getattr(cls, 'parameters', None)
    if declared is None:
        return {}
    if not isinstance(declared, Mapping):
        raise PluginError(spec, f'{cls.__name__}.parameters must be a mapping name -> default '
                          f'float, not {type(declared).__name__}')
    out: dict[str, ParameterSpec] = {}
    for name, entry in declared.items():
        if not isinstance(name, str) or not _NAME.match(name):
            raise PluginError(spec, f'parameter name {name!r} is not a ROS parameter name '
                              '([A-Za-z][A-Za-z0-9_]*)')
        if name in RESERVED_NAMES:
            raise PluginError(spec, f'parameter name {name!r} is reserved by the controller '
                              f'node ({", ".join(sorted(RESERVED_NAMES))})')
        if isinstance(entry, Mapping):
            unknown = set(entry) - set(_SPEC_KEYS)
            if unknown:
                raise PluginError(spec, f'parameter {name!r}: unknown keys '
                                  f'{sorted(unknown)} (allowed: {", ".join(_SPEC_KEYS)})')
            if 'default' not in entry:
                raise PluginError(spec, f'parameter {name!r} has no default')
            default = entry['default']
            low = _bound(spec, name, 'low', entry.get('low'), -math.inf)
            high = _bound(spec, name, 'high', entry.get('high'), math.inf)
            unit = entry.get('unit', '') or ''
            description = entry.get('description', '') or ''
            if not isinstance(unit, str) or not isinstance(description, str):
                raise PluginError(spec, f'parameter {name!r}: unit and description must be '
                                  'text')
        else:
            default, low, high, unit, description = entry, -math.inf, math.inf, '', ''
        if isinstance(default, bool) or not isinstance(default, (int, float)):
            raise PluginError(spec, f'parameter {name!r}: default {default!r} is not a float '
                              '(parameters must be a mapping of floats)')
        if low > high:
            raise PluginError(spec, f'parameter {name!r}: low = {low:g} > high = {high:g}')
        parameter = ParameterSpec(name, float(default), low, high, unit, description)
        try:
            parameter.check(default)
        except ValueError as error:
            raise PluginError(spec, f'default {error}') from None
        out[name] = parameter
    return out


def validate_parameters(specs: Mapping[str, ParameterSpec], values: Mapping[str, Any],
                        controller: str = 'the controller') -> dict[str, float]:
    """Every declared parameter's value: ``values`` checked, defaults for the others.

    :raises ValueError: a name not declared (with a did-you-mean) or a value that breaks its
        rule (naming the parameter, the value and the rule).
    """
    for name in values:
        if name not in specs:
            close = difflib.get_close_matches(str(name), sorted(specs), n=1)
            hint = f' (did you mean {close[0]}?)' if close else ''
            declared = ', '.join(sorted(specs)) or 'none'
            raise ValueError(f'{name} is not a parameter of {controller}{hint}; it declares: '
                             f'{declared}')
    return {name: (p.check(values[name]) if name in values else p.default)
            for name, p in specs.items()}


# --- the running instance -------------------------------------------------------------------

class Controller:
    """An instance of a plug-in with the checks of the module docstring around it.

    :param spec: the spec it was loaded from (named in every failure).
    :param params: parameter values (validated; defaults for the missing ones).
    :param period: Tc, s.
    :param cls: the class (default: ``load_controller(spec)``).
    :raises PluginError: the class cannot be made with these parameters.
    :raises ValueError: a parameter value is refused.
    """

    def __init__(self, spec: str, params: Mapping[str, Any] | None = None,
                 period: float = 5e-4, cls: type | None = None) -> None:
        self.spec = spec
        self.cls = load_controller(spec) if cls is None else cls
        self.specs = parameter_specs(self.cls, spec)
        self.period = float(period)
        self.is_paper = issubclass(self.cls, PaperController)
        if self.is_paper:
            # the paper's parameters are its gains (a ControllerGains or a dict of fields)
            self.params = params if isinstance(params, ControllerGains) else dict(params or {})
        else:
            self.params = validate_parameters(self.specs, params or {}, repr(spec))
        self.impl = self._make()
        self._state_names: tuple[str, ...] | None = None

    def _make(self) -> Any:
        try:
            params = (self.params if isinstance(self.params, ControllerGains)
                      else dict(self.params))
            return self.cls(params, self.period)
        except ValueError as error:
            if self.is_paper:
                raise
            raise PluginError(self.spec, f'{self.cls.__name__}(params, period) raised '
                              f'{_one_line_exception(error)}') from None
        except Exception as error:  # noqa: BLE001 - a user's constructor can raise anything
            raise PluginError(self.spec, f'{self.cls.__name__}(params, period) raised '
                              f'{_one_line_exception(error)}') from None

    def step(self, t: float, measurement: Any) -> tuple[float, float, float]:
        """``impl.step`` on a fresh float64 copy of the measurement; the command as 3 floats.

        Finiteness is not checked here (:meth:`check_finite`): the loops check the plant's
        state first, so that a diverged plant is reported as such.

        :raises ControllerFault: step raised, or did not return 3 real numbers.
        """
        y = np.array(measurement, dtype=np.float64)
        try:
            out = self.impl.step(t, y)
        except Exception as error:  # noqa: BLE001 - contained and named
            raise ControllerFault(self.spec, t, f'step raised '
                                  f'{_one_line_exception(error)}') from error
        try:
            if isinstance(out, np.ndarray):
                if out.shape != (COMMAND_SIZE,):
                    raise TypeError
                values = out.tolist()
            else:
                values = list(out)
            if len(values) != COMMAND_SIZE or any(
                    isinstance(v, bool) or not isinstance(v, (int, float, np.integer,
                                                              np.floating)) for v in values):
                raise TypeError
        except TypeError:
            raise ControllerFault(self.spec, t, f'step returned {_short(out)}: expected 3 '
                                  'real numbers (u, γ1, γ2)') from None
        return float(values[0]), float(values[1]), float(values[2])

    def check_finite(self, t: float, command: tuple[float, float, float]) -> None:
        """:raises ControllerFault: the command is not finite."""
        if not (math.isfinite(command[0]) and math.isfinite(command[1])
                and math.isfinite(command[2])):
            raise ControllerFault(self.spec, t, f'step returned a command that is not finite: '
                                  f'(u, γ1, γ2) = {command}')

    def checked_step(self, t: float, measurement: Any) -> tuple[float, float, float]:
        """:meth:`step` then :meth:`check_finite`."""
        command = self.step(t, measurement)
        self.check_finite(t, command)
        return command

    def reset(self) -> None:
        """``impl.reset()``, or a new instance when the class has none.

        :raises ControllerFault: reset raised.
        """
        try:
            if callable(getattr(self.impl, 'reset', None)):
                self.impl.reset()
            else:
                self.impl = self._make()
        except PluginError as error:
            raise ControllerFault(self.spec, None, error.reason) from None
        except Exception as error:  # noqa: BLE001
            raise ControllerFault(self.spec, None,
                                  f'reset raised {_one_line_exception(error)}') from error

    def state(self, t: float | None = None) -> dict[str, float]:
        """``impl.state()`` checked: {} when the class has none.

        :raises ControllerFault: state raised, did not return a mapping name -> number, or
            changed its names.
        """
        if not callable(getattr(self.impl, 'state', None)):
            return {}
        try:
            values = self.impl.state()
        except Exception as error:  # noqa: BLE001
            raise ControllerFault(self.spec, t, f'state raised '
                                  f'{_one_line_exception(error)}') from error
        if not isinstance(values, Mapping):
            raise ControllerFault(self.spec, t, f'state() returned {_short(values)}: expected '
                                  'a dict name -> float')
        names = tuple(values)
        if self._state_names is None:
            bad = [n for n in names if not isinstance(n, str) or not n]
            if bad:
                raise ControllerFault(self.spec, t, f'state() names {bad!r} are not names')
            self._state_names = names
        elif names != self._state_names:
            raise ControllerFault(self.spec, t, f'state() changed its names from '
                                  f'{list(self._state_names)} to {list(names)}')
        out = {}
        for name, value in values.items():
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer,
                                                                 np.floating)):
                raise ControllerFault(self.spec, t, f'state()[{name!r}] = {_short(value)} is '
                                      'not a number')
            out[name] = float(value)
        return out

    @property
    def state_names(self) -> tuple[str, ...] | None:
        """The names of the first :meth:`state` call (None before it)."""
        return self._state_names


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + '...'


# --- the compiled form ----------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class CompiledForm:
    """What the batch loop needs of a plug-in's compiled form, made for one run.

    :ivar step: the numba dispatcher of the step.
    :ivar state: (n,) the initial state vector (a fresh copy per run).
    :ivar parameters: (m,) the parameter vector.
    :ivar state_names: the names of the recorded ``x[:S]``.
    """

    step: Any
    state: NDArray[np.float64]
    parameters: NDArray[np.float64]
    state_names: tuple[str, ...]


def compiled_form(controller: Controller) -> CompiledForm | None:
    """The compiled form of a running plug-in's class for a run (None: it has none).

    :raises PluginError: its functions raise, or return vectors of the wrong kind.
    """
    form = getattr(controller.cls, 'compiled', None)
    if form is None:
        return None
    spec = controller.spec
    params = (controller.params if isinstance(controller.params, ControllerGains)
              else dict(controller.params))
    try:
        size = int(form.state_size(params))
        x0 = np.ascontiguousarray(form.initial_state(params, controller.period),
                                  dtype=np.float64).copy()
        p = np.ascontiguousarray(form.parameter_vector(params, controller.period),
                                 dtype=np.float64).copy()
    except Exception as error:  # noqa: BLE001
        raise PluginError(spec, f'compiled form: {_one_line_exception(error)}') from None
    if x0.shape != (size,):
        raise PluginError(spec, f'compiled.initial_state gave shape {x0.shape}, state_size '
                          f'says ({size},)')
    if p.ndim != 1 or p.size < 1:
        raise PluginError(spec, f'compiled.parameter_vector gave shape {p.shape}: expected '
                          '(m,) with m >= 1')
    if x0.size == 0:
        x0 = np.zeros(1)
    names = tuple(getattr(form, 'state_names', ()) or ())
    if len(names) > size:
        raise PluginError(spec, f'compiled.state_names has {len(names)} names for a state of '
                          f'{size}')
    return CompiledForm(form.step, x0, p, names)


class CompiledPlugin:
    """Base class for a plug-in whose law is written once, as its compiled form.

    Subclasses set ``compiled`` (see the module docstring) and ``parameters``; this class
    gives them the Python ``step`` (the compiled step called on numpy arrays: the same bits as
    the batch loop), ``reset`` and ``state`` (the ``state_names`` entries of x).
    """

    compiled: Any = None
    parameters: Mapping[str, Any] = {}

    def __init__(self, params: Mapping[str, float], period: float) -> None:
        form = type(self).compiled
        self._params = dict(params)
        self._period = float(period)
        self._p = np.ascontiguousarray(form.parameter_vector(self._params, self._period),
                                       dtype=np.float64)
        self._names = tuple(getattr(form, 'state_names', ()) or ())
        self._u = np.zeros(COMMAND_SIZE)
        self.reset()

    def reset(self) -> None:
        form = type(self).compiled
        x = np.ascontiguousarray(form.initial_state(self._params, self._period),
                                 dtype=np.float64).copy()
        self._x = x if x.size else np.zeros(1)

    def step(self, t: float, measurement: NDArray[np.float64]) -> tuple[float, float, float]:
        y = np.ascontiguousarray(measurement, dtype=np.float64)
        type(self).compiled.step(float(t), y, self._x, self._p, self._u)
        return float(self._u[0]), float(self._u[1]), float(self._u[2])

    def state(self) -> dict[str, float]:
        return {name: float(self._x[i]) for i, name in enumerate(self._names)}


# --- the paper's controller -------------------------------------------------------------------

#: controller_state names of the paper's controller (the estimates used, then e and ζ1-3).
PAPER_STATE_NAMES: tuple[str, ...] = (
    'K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat', 'D1_hat', 'D2_hat', 'D3_hat',
    'e', 'zeta1', 'zeta2', 'zeta3',
)


def _paper_parameters() -> dict[str, float]:
    defaults = ControllerGains()
    return {f.name: getattr(defaults, f.name) for f in dataclasses.fields(ControllerGains)
            if isinstance(getattr(defaults, f.name), float)
            and f.name not in ('control_period', 'link_length')}


class _PaperCompiled:
    """Compiled form of the paper's laws: ``core.compiled.paper_step``.

    x (20,) = [estimates used in the last command (8), e, ζ1, ζ2, ζ3, estimates for the next
    sample (8)]; p (19,) = ``gains_vector(gains)`` then Tc.
    """

    state_names = PAPER_STATE_NAMES

    @staticmethod
    def step(t, y, x, p, u):  # pragma: no cover - replaced below by the jitted function
        raise NotImplementedError

    @staticmethod
    def state_size(params: Mapping[str, Any]) -> int:
        return _paper_compiled.PAPER_STEP_STATE_SIZE

    @staticmethod
    def initial_state(params: Mapping[str, Any], period: float) -> NDArray[np.float64]:
        return _paper_compiled.paper_initial_vector(PaperController.gains_of(params, period))

    @staticmethod
    def parameter_vector(params: Mapping[str, Any], period: float) -> NDArray[np.float64]:
        return _paper_compiled.paper_parameter_vector(PaperController.gains_of(params, period))


_PaperCompiled.step = staticmethod(_paper_compiled.paper_step)


class PaperController:
    """The paper's boundary robust adaptive controller (eqs. 8-27) as a plug-in.

    ``step`` is :func:`timo_controller_node.core.laws.update` (the command with the estimates
    held before the sample, then one forward-Euler step of the adaptive laws), so every loop
    that ran the laws before gives the same bits through the plug-in.

    ``params`` may hold any field of :class:`ControllerGains` (``adaptation_gain1/2`` as pairs,
    ``project_inertia_estimates`` as a bool; ``control_period`` is the ``period``);
    :attr:`parameters` lists the float ones.  ``state()`` gives the estimates used in the
    command just answered, then e and ζ1-3 (:data:`PAPER_STATE_NAMES`, what
    ``controller_state`` carries).
    """

    parameters = _paper_parameters()
    compiled = _PaperCompiled

    def __init__(self, params: Mapping[str, Any], period: float) -> None:
        self.gains = self.gains_of(params, period)
        self.period = self.gains.control_period
        self.reset()

    @staticmethod
    def gains_of(params: Mapping[str, Any], period: float) -> ControllerGains:
        """The validated gains: ``params`` over the paper's defaults, Tc = ``period``.

        :raises ValueError: from :class:`ControllerGains`, naming the field and the range.
        """
        if isinstance(params, ControllerGains):
            return dataclasses.replace(params, control_period=float(period))
        changes = dict(params)
        changes['control_period'] = float(period)
        for name in ('adaptation_gain1', 'adaptation_gain2'):
            if name in changes:
                changes[name] = tuple(changes[name])
        return ControllerGains(**changes)

    @classmethod
    def from_gains(cls, gains: ControllerGains) -> PaperController:
        """An instance running ``gains`` (Tc = ``gains.control_period``)."""
        return cls(gains, gains.control_period)

    def reset(self) -> None:
        self.estimates: ControllerState = initial_state(self.gains)
        self.used: ControllerState = self.estimates
        self.diagnostics: tuple[float, float, float, float] = (math.nan,) * 4

    def step(self, t: float, measurement: Any) -> tuple[float, float, float]:
        command, new, diagnostics = update(self.estimates, measurement, self.gains,
                                           self.period)
        self.used = self.estimates
        self.estimates = new
        self.diagnostics = diagnostics
        return command

    def state(self) -> dict[str, float]:
        return dict(zip(PAPER_STATE_NAMES, (*self.used, *self.diagnostics), strict=True))


assert MEASUREMENT_SIZE == 10 and COMMAND_SIZE == 3
