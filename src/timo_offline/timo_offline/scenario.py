"""Scenario files: one YAML, in the ROS 2 ``--params-file`` layout, describes a run.

The file has a ``timo_plant: ros__parameters:`` section (the plant's physical parameters, the
grid and step, the initial state, the disturbance, run length and recording decimation) and a
``timo_controller: ros__parameters:`` section (the fields of
:class:`timo_controller_node.core.ControllerGains`).  The ROS nodes read the same file with
``--ros-args --params-file``; :func:`load_scenario` reads it for the one-process runner.
Values missing from the file keep the defaults of the paper's scenario.

One set of rules: :func:`load_scenario` accepts exactly the values the nodes accept from the
same file and from ``-p`` (``--set section.name=value`` is passed to the node as
``-p name:=value``), and refuses the others with the node's reason: rcl's YAML typing and
rclpy's type and range checks (:mod:`timo_offline.params`: ``tip_mass: 3`` is an integer and
refused, ``k1: "50"`` a string and refused, ``control_period: 5e-4`` a double and taken,
``hub_clamped: maybe`` a string and refused), then the cores' own validation, the one the
nodes run.  Stricter than the nodes, on purpose: a section or parameter the nodes do not know
is an error (a node ignores it silently, so a typo would run the default), and the plant's and
the controller's ``control_period`` must be equal (each node alone cannot see the other's).
"""
from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from timo_controller_node import plugins
from timo_controller_node.core import ControllerGains
from timo_offline import params
from timo_offline.params import ROS_PARAMETERS, ScenarioError
from timo_sim_node.core import InitialState, PlantParameters, realism, shadow
from timo_sim_node.core.realism import KEYS as REALISM_KEYS
from timo_sim_node.core.realism import Realism, ScheduledEvent
from timo_sim_node.core.run import NODE_ONLY_KEYS, RunSettings

__all__ = ['PAPER_SCENARIO', 'Scenario', 'ScenarioError', 'declaration', 'load_scenario',
           'load_shadow_scenario', 'node_overrides', 'params_file_values', 'parse_override',
           'scenario_from_dict', 'set_value', 'unknown_parameter', 'varied_keys', 'with_values']

PLANT_SECTION = 'timo_plant'
CONTROLLER_SECTION = 'timo_controller'


def _config_dir() -> Path:
    """``share/timo_bringup/config`` of the install (the ament index), else the source tree's
    ``src/timo_bringup/config`` (a checkout used without the index)."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory('timo_bringup')) / 'config'
    except (LookupError, ValueError, OSError):
        return Path(__file__).resolve().parents[2] / 'timo_bringup' / 'config'


#: The shipped scenario files: timo_bringup's config/ (ROS configuration lives in bringup).
CONFIG_DIR = _config_dir()
PAPER_SCENARIO = CONFIG_DIR / 'paper_scenario.yaml'

#: Keys of the plant section that are not PlantParameters fields: the run's own settings.
RUN_KEYS = tuple(f.name for f in dataclasses.fields(RunSettings) if f.name != 'time_step')


@dataclass(frozen=True)
class Scenario:
    """A validated run description: plant, gains and the plant's run settings.

    :param plant: true plant parameters (only the plant sees them).
    :param gains: controller gains and design constants.
    :param duration: simulated time, s; a whole number of control periods.
    :param control_period: Tc, s; an integer multiple of the plant step; equal to
        ``gains.control_period`` (the adaptive laws are integrated over the sampling period).
    :param initial_shape: ``'paper'`` (ω = φ = z/(2l)) or ``'rest'``.
    :param initial_hub_angle: θ(0), rad.
    :param disturbance: ``'paper'`` (eqs. 61-62) or ``'zero'``.
    :param profile_decimation: profiles and energy recorded every this many control periods.
    :param disturbance_scale: factor on d1, d2, d3 (>= 0; 1.0: the named disturbance as is).
    :param realism: actuator limits and lag, sensor model, events (plant-section keys of
        :data:`timo_sim_node.core.realism.KEYS`; default: none, the paper's ideal loop).
    :param controller: the controller's spec (:mod:`timo_controller_node.plugins`; key
        ``controller`` of the controller section); ``'paper'``: the paper's, run with
        ``gains``.  Another controller runs with ``controller_parameters`` and Tc; ``gains``
        are then the paper's, unused (kept so that one file serves every controller).
    :param controller_parameters: the plug-in's parameter values given, ``((name, value),
        ...)`` (the others keep their defaults); empty for the paper's.
    """

    plant: PlantParameters = PlantParameters()
    gains: ControllerGains = ControllerGains()
    # the run settings' own defaults (the paper's scenario), not a second copy of them
    duration: float = RunSettings.duration
    control_period: float = RunSettings.control_period
    initial_shape: str = RunSettings.initial_shape
    initial_hub_angle: float = RunSettings.initial_hub_angle
    disturbance: str = RunSettings.disturbance
    profile_decimation: int = RunSettings.profile_decimation
    disturbance_scale: float = RunSettings.disturbance_scale
    realism: Realism = Realism()
    controller: str = plugins.PAPER
    controller_parameters: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if self.controller != plugins.PAPER or self.controller_parameters:
            cls = plugins.load_controller(self.controller)     # PluginError: exit 2
            if issubclass(cls, plugins.PaperController):
                if self.controller_parameters:
                    raise ValueError(f"the paper's controller takes its parameters as gains, "
                                     f'not {dict(self.controller_parameters)}')
            else:
                plugins.validate_parameters(plugins.parameter_specs(cls, self.controller),
                                            dict(self.controller_parameters),
                                            repr(self.controller))
        _ = self.run  # validates (the rules live in timo_sim_node.core.run)
        self.event_schedule()  # validates the events against the plant and the run
        if self.duration == 0:
            raise ValueError(f'duration = {self.duration!r} s (run until stopped) is for the ROS '
                             'nodes: a scenario run needs duration > 0')
        if abs(self.gains.control_period - self.control_period) > 1e-12 * self.control_period:
            raise ValueError(f'control_period = {self.gains.control_period!r} s of '
                             f'{CONTROLLER_SECTION} must equal control_period = '
                             f'{self.control_period!r} s of {PLANT_SECTION}: the adaptive laws '
                             'are integrated over the period at which the plant samples')

    @property
    def run(self) -> RunSettings:
        """The plant-side run settings (what the plant node reads as parameters)."""
        return RunSettings(time_step=self.plant.time_step, **{
            key: getattr(self, key) for key in RUN_KEYS})

    @property
    def steps_per_period(self) -> int:
        """Plant steps per control period."""
        return self.run.steps_per_period

    @property
    def periods(self) -> int:
        """Control periods in the run."""
        return self.run.periods

    def initial_state(self) -> InitialState:
        return self.run.initial_state(self.plant)

    def event_schedule(self) -> list[ScheduledEvent]:
        """The realism events by control instant, with the parameters after each."""
        return self.realism.schedule(self.plant, self.disturbance_scale, self.control_period,
                                     self.duration)

    def to_yaml_dict(self) -> dict[str, Any]:
        """The scenario in the params-file layout (what :func:`load_scenario` reads)."""
        plant = {f.name: getattr(self.plant, f.name) for f in dataclasses.fields(self.plant)}
        plant.update({key: getattr(self, key) for key in RUN_KEYS})
        plant.update(self.realism.changed_values())     # only options that are on
        controller = self.gains.to_dict()
        if self.controller != plugins.PAPER:          # the paper's files stay as they were
            controller['controller'] = self.controller
            controller.update(self.controller_parameters)
        return {section_keys(PLANT_SECTION)[0]: {ROS_PARAMETERS: plant},
                section_keys(CONTROLLER_SECTION)[0]: {ROS_PARAMETERS: controller}}

    @property
    def is_paper(self) -> bool:
        """The paper's controller runs (its gains are ``gains``)."""
        return (self.controller == plugins.PAPER
                or issubclass(plugins.load_controller(self.controller),
                              plugins.PaperController))

    def make_controller(self) -> plugins.Controller:
        """A new running instance of the scenario's controller (Tc = ``control_period``)."""
        if self.is_paper:
            return plugins.Controller(self.controller, self.gains, self.control_period)
        return plugins.Controller(self.controller, dict(self.controller_parameters),
                                  self.control_period)


def section_keys(name: str) -> tuple[str, ...]:
    """The YAML keys that address node ``name``: ``/**/name`` (any namespace: what the shipped
    files use, so ``-r __ns:=/arm2`` keeps its parameters), ``/name`` and ``name``."""
    return (f'/**/{name}', f'/{name}', name)


#: A section for every node (rcl's ``/**``): its parameters go to whichever node declares them.
ALL_NODES = '/**'

#: What rclpy declares on every node before the node's own parameters.
_RCLPY_DECLARATIONS = (params.boolean('use_sim_time'),
                       params.boolean('start_type_description_service'))


def _declarations(*items: params.Declaration) -> tuple[params.Declaration, ...]:
    return _RCLPY_DECLARATIONS + items


def _realism_declarations() -> tuple[params.Declaration, ...]:
    """The realism keys (:data:`timo_sim_node.core.realism.KEYS`, declared last by the plant
    node) with the ranges of :func:`timo_sim_node.core.realism.declared_range`."""
    out = []
    for name in REALISM_KEYS:
        declared = realism.declared_range(name)
        if declared is None:
            out.append(params.dynamic(name))
        elif declared[0] is int:
            out.append(params.integer(name, declared[1], declared[2]))
        else:
            out.append(params.double(name, declared[1], declared[2]))
    return tuple(out)


def _shadow_declarations() -> tuple[params.Declaration, ...]:
    """The shadow keys (:data:`timo_sim_node.core.shadow.KEYS`, declared after the realism
    keys by the plant node)."""
    out = []
    for name, (default, _, declared) in shadow.KEYS.items():
        if isinstance(default, bool):
            out.append(params.boolean(name))            # shadow_accept_misfit
        elif declared is None:
            out.append(params.string(name))
        else:
            out.append(params.double(name, declared[1], declared[2]))
    return tuple(out)


#: The plant node's parameters in its declaration order, with the type of each default and
#: the descriptor's range (``timo_sim_node.plant_node.PARAMETERS``; tests/test_scenario_rules.py
#: compares this table with what a running plant node describes).
PLANT_DECLARATIONS = _declarations(
    params.double('mass_per_length', 0.0, 1e6), params.double('tip_mass', 0.0, 1e6),
    params.double('length', 0.0, 1e3), params.double('bending_stiffness', 0.0, 1e9),
    params.double('rotary_inertia', 0.0, 1e6), params.double('tip_inertia', 0.0, 1e6),
    params.double('hub_inertia', 0.0, 1e6), params.double('shear_stiffness', 0.0, 1e9),
    params.integer('segments', 2, 10000), params.double('time_step', 0.0, 1.0),
    params.boolean('hub_clamped'), params.double('duration', 0.0, 1e7),
    params.double('control_period', 0.0, 10.0), params.string('initial_shape'),
    params.double('initial_hub_angle', -1e3, 1e3), params.string('disturbance'),
    params.double('disturbance_scale', 0.0, 1e6),
    params.integer('profile_decimation', 1, 1000000), params.string('mode'),
    params.double('real_time_factor', 0.001, 1000.0), params.boolean('busy_wait'),
    params.double('answer_grace', 0.0, 1.0),
    params.integer('realtime_priority', 0, 99), params.integer('realtime_cpu', -1, 1023),
    params.boolean('lock_memory'), params.boolean('freeze_gc'),
    params.double('controller_timeout', 0.001, 3600.0),
    params.double('resend_interval', 0.001, 60.0), params.double('give_up_timeout', 0.0, 1e7),
    params.string('frame_id'), params.double('divergence_bound', 1.0, 1e300),
    params.integer('start_subscribers', 1, 1000),
    params.integer('start_listeners', 0, 1000), params.dynamic('cpu_affinity'),
    *_realism_declarations(), *_shadow_declarations(),
)

_POSITIVE = (0.0, math.inf)
#: The controller node's parameters in its declaration order (``timo_controller_node.
#: controller_node._PARAMETERS``, then start_subscribers, start_listeners, open_loop,
#: max_stamp_jump and cpu_affinity, declared one by one after them).
CONTROLLER_DECLARATIONS = _declarations(
    params.string('controller'),
    *(params.double(name, *_POSITIVE) for name in ('k1', 'k2', 'k3', 'k4', 'k5')),
    params.double_array('adaptation_gain1'), params.double_array('adaptation_gain2'),
    *(params.double(name, *_POSITIVE)
      for name in ('chi1', 'chi2', 'chi3', 'iota1', 'iota2', 'iota3')),
    *(params.double(name) for name in ('theta_desired', 'k_hat0', 'm_hat0', 'ei_hat0', 'j_hat0',
                                       'ih_hat0', 'd1_hat0', 'd2_hat0', 'd3_hat0')),
    params.double('control_period', *_POSITIVE), params.double('link_length', *_POSITIVE),
    params.boolean('project_inertia_estimates'),
    params.integer('start_subscribers', 1, 1000), params.integer('start_listeners', 0, 1000),
    params.boolean('open_loop'), params.double('max_stamp_jump', 0.0, 1e6),
    params.dynamic('cpu_affinity'),
)

DECLARATIONS = {PLANT_SECTION: PLANT_DECLARATIONS, CONTROLLER_SECTION: CONTROLLER_DECLARATIONS}
#: Parameters rclpy declares itself, accepted in both sections and ignored offline.
RCLPY_KEYS = params.names(_RCLPY_DECLARATIONS)


def _addressed(key: str) -> tuple[str, ...]:
    """The node sections a params-file key addresses (none: not one of ours)."""
    if key == ALL_NODES:
        return (PLANT_SECTION, CONTROLLER_SECTION)
    return tuple(name for name in (PLANT_SECTION, CONTROLLER_SECTION)
                 if key in section_keys(name))


def set_value(document: dict[str, Any], section: str, name: str, value: Any) -> None:
    """Set ``section.name`` in a params-file document, whichever key form it uses."""
    key = next((k for k in section_keys(section) if k in document), section_keys(section)[0])
    document.setdefault(key, {}).setdefault(ROS_PARAMETERS, {})[name] = value


class _Values:
    """The parameter values each node section ends up with, and where each came from."""

    def __init__(self) -> None:
        self.values: dict[str, dict[str, Any]] = {PLANT_SECTION: {}, CONTROLLER_SECTION: {}}
        self.where: dict[str, dict[str, str]] = {PLANT_SECTION: {}, CONTROLLER_SECTION: {}}

    def set(self, section: str, name: str, value: Any, where: str) -> None:
        self.values[section][name] = value
        self.where[section][name] = where


def _collect(sections: list[params.Section], overrides: tuple[str, ...] | list[str],
             source: str) -> _Values:
    """Merge the file's sections in file order (a later one wins, as in rcl), then the
    ``--set`` overrides (as ``-p``, which wins over the file)."""
    merged = _Values()
    for section in sections:
        nodes = _addressed(section.key)
        if not nodes:
            raise ScenarioError(
                f'{source}: line {section.line}: unknown section {section.key!r}: expected '
                f'{section_keys(PLANT_SECTION)[0]!r} and {section_keys(CONTROLLER_SECTION)[0]!r}'
                f' (or {ALL_NODES!r}, /<node>, <node>)')
        for name, value in section.parameters.items():
            where = f'{source}: line {section.lines.get(name, section.line)}'
            targets = [node for node in nodes if name in params.names(DECLARATIONS[node])]
            if not targets and CONTROLLER_SECTION in nodes:
                # maybe a plug-in's parameter: judged once the controller is known
                targets = [CONTROLLER_SECTION]
            if not targets:
                raise ScenarioError(f'{where}: {_unknown(nodes, name)}')
            for node in targets:
                merged.set(node, name, value, where)
    for text in overrides:
        section, name, value = parse_override(text)
        merged.set(section, name, value, f'--set {text}')
    return merged


def _unknown(nodes: tuple[str, ...], name: str) -> str:
    """The message for a parameter no node of ``nodes`` declares (the node would ignore it
    and run its default, so a typo must not pass)."""
    known = list(dict.fromkeys(d.name for node in nodes for d in DECLARATIONS[node]))
    close = difflib.get_close_matches(name, known, n=1)
    hint = (f'did you mean {close[0]!r}?' if close else
            'known: ' + ', '.join(k for k in known if k not in RCLPY_KEYS))
    return (f'unknown {" or ".join(nodes)} parameter {name!r} ({hint} A node ignores a '
            'parameter it does not declare and runs its default)')


def _core(build, values: dict[str, Any], where: dict[str, str], source: str):
    """Run a core constructor (the nodes' own validation); its ValueError becomes a
    ScenarioError placed where the named parameter was set."""
    try:
        return build()
    except (ValueError, TypeError) as error:
        text = str(error)
        match = re.match(r'(\w+) = ', text)
        place = where.get(match.group(1), source) if match else source
        raise ScenarioError(f'{place}: {text}', text) from None


def _check_plant_node_settings(values: dict[str, Any], where: dict[str, str],
                               source: str) -> None:
    """The plant node's own settings (mode, pacing, time-outs, CPUs), validated by the
    node's NodeSettings; imported only when the scenario sets one (it imports rclpy)."""
    if not any(key in values for key in NODE_ONLY_KEYS):
        return
    from timo_sim_node.plant_node import NodeSettings

    defaults = NodeSettings()
    _core(lambda: NodeSettings(**{key: values.get(key, getattr(defaults, key))
                                  for key in NODE_ONLY_KEYS}), values, where, source)


def _check_controller_node_settings(values: dict[str, Any], where: dict[str, str],
                                    source: str) -> None:
    if 'cpu_affinity' in values:
        from timo_msgs_py.runtime import parse_cpu_list

        _core(lambda: parse_cpu_list(values['cpu_affinity']), values, where, source)


def _scenario(merged: _Values, source: str) -> Scenario:
    """Apply the nodes' rules in the nodes' order: rclpy's declaration checks, then each
    node's core validation; then the one rule that needs both nodes (equal periods)."""
    plant_values, plant_where = merged.values[PLANT_SECTION], merged.where[PLANT_SECTION]
    gain_values, gain_where = merged.values[CONTROLLER_SECTION], merged.where[CONTROLLER_SECTION]
    params.check_declared(PLANT_DECLARATIONS, plant_values, plant_where)
    for declaration in PLANT_DECLARATIONS[len(_RCLPY_DECLARATIONS):]:
        # the plant reads every parameter with get_parameter, which refuses a NOT_SET one
        # (the controller passes it on: its core names it)
        if declaration.name in plant_values and plant_values[declaration.name] is None:
            reason = params.uninitialized(declaration.name)
            raise ScenarioError(f'{plant_where[declaration.name]}: {reason} (an empty value: '
                                'write one)', reason)
    plant = _core(lambda: PlantParameters(**{k: v for k, v in plant_values.items()
                                             if k in PLANT_FIELDS}),
                  plant_values, plant_where, source)
    run = {key: plant_values[key] for key in RUN_KEYS if key in plant_values}
    _core(lambda: RunSettings(time_step=plant.time_step, **run), plant_values, plant_where,
          source)
    _check_plant_node_settings(plant_values, plant_where, source)
    options = _core(lambda: Realism.from_values({key: plant_values[key] for key in REALISM_KEYS
                                                 if key in plant_values}),
                    plant_values, plant_where, source)
    _core(lambda: shadow.ShadowSettings.from_values(plant_values), plant_values, plant_where,
          source)
    params.check_declared(CONTROLLER_DECLARATIONS, gain_values, gain_where)
    spec = gain_values.get('controller', plugins.PAPER)
    plugin_values = plugin_parameters(spec, {k: v for k, v in gain_values.items()
                                             if k not in CONTROLLER_NAMES}, gain_where,
                                      source)
    gains = {k: tuple(v) if isinstance(v, list) else v for k, v in gain_values.items()
             if k in GAIN_FIELDS}
    controller = _core(lambda: ControllerGains(**gains), gain_values, gain_where, source)
    _check_controller_node_settings(gain_values, gain_where, source)
    try:
        return Scenario(plant=plant, gains=controller, realism=options, **run,
                        controller=spec, controller_parameters=plugin_values)
    except ValueError as error:
        if str(error).startswith(realism.EVENTS):     # an event outside the run or the plant
            place = plant_where.get(realism.EVENTS, source)
        else:
            place = (gain_where.get('control_period') or plant_where.get('control_period')
                     or source)
        raise ScenarioError(f'{place}: {error}') from None


PLANT_FIELDS = frozenset(PlantParameters.field_names())
GAIN_FIELDS = frozenset(f.name for f in dataclasses.fields(ControllerGains))
CONTROLLER_NAMES = frozenset(params.names(CONTROLLER_DECLARATIONS))


def plugin_declarations(spec: str) -> tuple[params.Declaration, ...]:
    """What the controller node declares for the plug-in ``spec``'s parameters (doubles
    within their bounds); none for the paper's (its gains are declared always).

    :raises PluginError: the spec does not load.
    """
    cls = plugins.load_controller(spec)
    if issubclass(cls, plugins.PaperController):
        return ()
    return tuple(params.double(p.name, p.low if math.isfinite(p.low) else None,
                               p.high if math.isfinite(p.high) else None)
                 for p in plugins.parameter_specs(cls, spec).values())


def plugin_parameters(spec: str, values: dict[str, Any], where: dict[str, str], source: str
                      ) -> tuple[tuple[str, float], ...]:
    """The plug-in parameter values of a controller section: ``values`` are the names the
    controller node does not always declare; each must be one of ``spec``'s parameters (a
    name it does not declare is refused with a did-you-mean: the node would ignore it), of
    the node's type (a double) and within its rule.

    :raises ScenarioError: where the refused value was set, and why.
    """
    try:
        declarations = plugin_declarations(spec)
    except plugins.PluginError as error:        # a file's or a --set's controller value
        # "timo_controller.controller 'spec': reason"
        raise ScenarioError(f'{where.get("controller", source)}: {CONTROLLER_SECTION}.{error}'
                            ) from None
    declared = params.names(declarations)
    for name in values:
        if name not in declared:
            known = [*declared, *(n for n in CONTROLLER_NAMES if n not in RCLPY_KEYS)]
            close = difflib.get_close_matches(name, known, n=1)
            hint = (f'did you mean {close[0]!r}?' if close else
                    'it declares: ' + (', '.join(declared) or 'none') + '.')
            raise ScenarioError(
                f'{where.get(name, source)}: unknown {CONTROLLER_SECTION} parameter {name!r} '
                f'for controller {spec!r} ({hint} A node ignores a parameter it does not '
                'declare and runs its default)')
    params.check_declared(declarations, values, where)
    specs = plugins.parameter_specs(plugins.load_controller(spec), spec) if declared else {}
    for name, value in values.items():
        try:
            specs[name].check(value)
        except ValueError as error:
            raise ScenarioError(f'{where.get(name, source)}: {error}', str(error)) from None
    return tuple(sorted((name, float(value)) for name, value in values.items()))


@functools.cache
def varied_keys(section: str) -> tuple[str, ...]:
    """The parameters of node ``section`` a :class:`Scenario` holds, in declaration order: the
    ones a sweep can vary.  The others (rclpy's, the nodes' pacing, time-outs, CPUs, ...) do
    not change an offline run."""
    held = (PLANT_FIELDS | set(RUN_KEYS) | set(REALISM_KEYS) if section == PLANT_SECTION
            else GAIN_FIELDS)
    return tuple(d.name for d in DECLARATIONS[section] if d.name in held)


def declaration(section: str, name: str) -> params.Declaration:
    """What node ``section`` declares for parameter ``name`` (type and range).

    :raises ScenarioError: a parameter the node does not declare (with "did you mean")."""
    for item in DECLARATIONS[section]:
        if item.name == name:
            return item
    raise ScenarioError(unknown_parameter(section, name))


def unknown_parameter(section: str, name: str) -> str:
    """The loader's message for a parameter node ``section`` does not declare."""
    return _unknown((section,), name)


def with_values(base: Scenario, values: dict[tuple[str, str], Any], where: str = 'scenario'
                ) -> Scenario:
    """``base`` with parameter values set, by the rules :func:`scenario_from_dict` applies to a
    params file with those values: rclpy's declaration checks of each value (type, range,
    an unset value), then the cores' validation of the whole plant, run, realism options,
    gains and scenario.  It reads no YAML, so it costs ~0.1 ms instead of ~8 ms: a sweep builds
    each of its points with it (``tests/test_sweep.py`` checks both give equal scenarios and
    the same refusals).

    :param values: ``{(section, name): value}`` of parameters :func:`varied_keys` lists.
    :param where: the place named in a refusal's message.
    :raises ScenarioError: ``<where>: <section>.<name> = <value>: <the node's reason>``.
    """
    changed: dict[str, dict[str, Any]] = {PLANT_SECTION: {}, CONTROLLER_SECTION: {}}
    spec = values.get((CONTROLLER_SECTION, 'controller'), base.controller)
    plugin_values = dict(base.controller_parameters) if spec == base.controller else {}
    plugin_given: dict[str, Any] = {}
    for (section, name), value in values.items():
        if section == CONTROLLER_SECTION and (name == 'controller'
                                              or name not in CONTROLLER_NAMES):
            if name != 'controller':
                plugin_given[name] = value
            continue
        if name not in varied_keys(section):
            declaration(section, name)              # an unknown name: "did you mean"
            raise ScenarioError(f'{where}: {section}.{name} is a setting of the node, not of '
                                'the run it computes')
        changed[section][name] = value
    plant_values, gain_values = changed[PLANT_SECTION], changed[CONTROLLER_SECTION]
    plant_where = {name: f'{where}: {PLANT_SECTION}.{name} = {value!r}'
                   for name, value in plant_values.items()}
    gain_where = {name: f'{where}: {CONTROLLER_SECTION}.{name} = {value!r}'
                  for name, value in gain_values.items()}
    params.check_declared(PLANT_DECLARATIONS, plant_values, plant_where)
    for item in PLANT_DECLARATIONS:
        if item.name in plant_values and plant_values[item.name] is None:
            reason = params.uninitialized(item.name)
            raise ScenarioError(f'{plant_where[item.name]}: {reason} (an empty value: write '
                                'one)', reason)
    plant = base.plant
    new_plant = {k: v for k, v in plant_values.items() if k in PLANT_FIELDS}
    if new_plant:
        plant = _core(lambda: dataclasses.replace(base.plant, **new_plant), plant_values,
                      plant_where, where)
    run = {key: getattr(base, key) for key in RUN_KEYS}
    run.update({k: v for k, v in plant_values.items() if k in RUN_KEYS})
    _core(lambda: RunSettings(time_step=plant.time_step, **run), plant_values, plant_where,
          where)
    options = base.realism
    new_options = {k: v for k, v in plant_values.items() if k in REALISM_KEYS}
    if new_options:
        options = _core(lambda: Realism.from_values({**base.realism.values(), **new_options}),
                        plant_values, plant_where, where)
    params.check_declared(CONTROLLER_DECLARATIONS, gain_values, gain_where)
    gains = base.gains
    if gain_values:
        gains = _core(lambda: dataclasses.replace(base.gains, **{
            k: tuple(v) if isinstance(v, list) else v for k, v in gain_values.items()}),
            gain_values, gain_where, where)
    if (CONTROLLER_SECTION, 'controller') in values:
        params.check_declared(CONTROLLER_DECLARATIONS, {'controller': spec},
                              {'controller': f'{where}: {CONTROLLER_SECTION}.controller = '
                                             f'{spec!r}'})
    plugin_values.update(plugin_parameters(
        spec, plugin_given, {name: f'{where}: {CONTROLLER_SECTION}.{name} = {value!r}'
                             for name, value in plugin_given.items()}, where))
    try:
        return Scenario(plant=plant, gains=gains, realism=options, **run, controller=spec,
                        controller_parameters=tuple(sorted(plugin_values.items())))
    except ValueError as error:
        if str(error).startswith(realism.EVENTS):
            place = plant_where.get(realism.EVENTS, where)
        else:
            place = (gain_where.get('control_period') or plant_where.get('control_period')
                     or where)
        raise ScenarioError(f'{place}: {error}') from None


def scenario_from_dict(document: dict[str, Any], source: str = 'scenario') -> Scenario:
    """Build a :class:`Scenario` from a params-file document (see the module docstring): the
    scenario of the file ``yaml.safe_dump(document)``, read with the nodes' rules."""
    return load_scenario_text(yaml.safe_dump(document, sort_keys=False), source)


def load_scenario_text(text: str, source: str = 'scenario',
                       overrides: tuple[str, ...] | list[str] = ()) -> Scenario:
    """Build a :class:`Scenario` from the text of a params file and ``--set`` overrides."""
    sections = params.parse_params_file(text, source)
    return _scenario(_collect(sections, overrides, source), source)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``'timo_plant.tip_mass=3.0'`` → ``('timo_plant', 'tip_mass', 3.0)``: the value as a
    node reads ``-p tip_mass:=3.0`` (rcl's YAML typing, :mod:`timo_offline.params`)."""
    section, name, value = _split_override(text)
    return section, name, params.parse_value(value, f'--set {text}')


def _split_override(text: str) -> tuple[str, str, str]:
    key, sep, value = text.partition('=')
    section, dot, name = key.partition('.')
    if not sep or not dot or section not in (PLANT_SECTION, CONTROLLER_SECTION) or not name:
        raise ScenarioError(f'--set {text}: must look like {PLANT_SECTION}.<name>=<value> or '
                            f'{CONTROLLER_SECTION}.<name>=<value>')
    if name not in params.names(DECLARATIONS[section]) and section != CONTROLLER_SECTION:
        # a controller name the node does not always declare may be a plug-in's parameter:
        # the scenario judges it once the controller is known
        raise ScenarioError(f'--set {text}: {_unknown((section,), name)}')
    return section, name, value


def node_overrides(texts: tuple[str, ...] | list[str]) -> dict[str, dict[str, str]]:
    """``section.name=value`` overrides grouped by node section, as ``-p name:=value`` for
    that node: ``{'timo_plant': {...}, 'timo_controller': {...}}`` (both keys always there).
    The values are the texts as given, so the node parses exactly what
    :func:`load_scenario` checked."""
    grouped: dict[str, dict[str, str]] = {PLANT_SECTION: {}, CONTROLLER_SECTION: {}}
    for text in texts:
        parse_override(text)
        section, name, value = _split_override(text)
        grouped[section][name] = value
    return grouped


def params_file_values(values: dict[str, object]) -> dict[str, object]:
    """``{name: -p text or value}`` → the values a params file must hold for the node to read
    the same: a text is typed as rcl types ``-p name:=<text>`` (``'3.0'`` a double, ``'[1, 2]'``
    an integer array), any other value is kept.  A YAML dump of the texts themselves would
    quote them, and the node would refuse a string for a double."""
    return {name: params.parse_value(value, f'{name}:={value}') if isinstance(value, str)
            else value for name, value in values.items()}


def read_scenario_file(path: str | Path) -> str:
    """The text of a scenario file; every way of failing names the file."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f'{path}: no such scenario file') from None
    except IsADirectoryError:
        raise ScenarioError(f'{path}: is a directory, not a scenario file') from None
    except PermissionError:
        raise ScenarioError(f'{path}: cannot be read (permission denied)') from None
    except OSError as error:
        raise ScenarioError(f'{path}: cannot be read ({error.strerror or error})') from None
    try:
        return data.decode('utf-8')
    except UnicodeDecodeError as error:
        raise ScenarioError(
            f'{path}: not a text file (byte {data[error.start]:#04x} at offset {error.start} '
            'is not UTF-8): a scenario is a YAML params file') from None


def load_shadow_scenario(path: str | Path | None = None, overrides: tuple[str, ...] = ()
                         ) -> tuple[Scenario, shadow.ShadowSettings]:
    """:func:`load_scenario`, and the shadow settings of its plant section (the node-only
    ``shadow_*`` keys a plant in ``mode: shadow`` reads, which a :class:`Scenario` does not
    hold), with the same rules."""
    path = Path(path) if path is not None else PAPER_SCENARIO
    text = read_scenario_file(path)
    merged = _collect(params.parse_params_file(text, str(path)), overrides, str(path))
    scenario = _scenario(merged, str(path))
    return scenario, shadow.ShadowSettings.from_values(merged.values[PLANT_SECTION])


def load_scenario(path: str | Path | None = None, overrides: tuple[str, ...] = ()) -> Scenario:
    """Read a scenario file (default: the paper's) and apply ``section.name=value`` overrides,
    with the rules the nodes apply to the same file and ``-p`` values.

    :raises ScenarioError: (a ValueError) naming the file or the ``--set`` text, the line,
        the parameter and the reason.
    """
    path = Path(path) if path is not None else PAPER_SCENARIO
    return load_scenario_text(read_scenario_file(path), str(path), overrides)
