"""Scenario files: one YAML, in the ROS 2 ``--params-file`` layout, describes a run.

The file has a ``timo_plant: ros__parameters:`` section (the plant's physical parameters, the
grid and step, the initial state, the disturbance, run length and recording decimation) and a
``timo_controller: ros__parameters:`` section (the fields of
:class:`timo_controller_node.core.ControllerGains`).  The ROS nodes read the same file with
``--ros-args --params-file``; :func:`load_scenario` reads it for the one-process runner.
Values missing from the file keep the defaults of the paper's scenario; unknown keys are
errors (a typo must not silently run the paper's value).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from timo_controller_node.core import ControllerGains
from timo_controller_node.core.gains import NODE_ONLY_KEYS as CONTROLLER_NODE_ONLY_KEYS
from timo_sim_node.core import InitialState, PlantParameters
from timo_sim_node.core.realism import KEYS as REALISM_KEYS
from timo_sim_node.core.realism import Realism, ScheduledEvent
from timo_sim_node.core.run import NODE_ONLY_KEYS, RunSettings

PLANT_SECTION = 'timo_plant'
CONTROLLER_SECTION = 'timo_controller'
ROS_PARAMETERS = 'ros__parameters'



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

    def __post_init__(self) -> None:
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
        return {section_keys(PLANT_SECTION)[0]: {ROS_PARAMETERS: plant},
                section_keys(CONTROLLER_SECTION)[0]: {ROS_PARAMETERS: self.gains.to_dict()}}


def section_keys(name: str) -> tuple[str, ...]:
    """The YAML keys that address node ``name``: ``/**/name`` (any namespace: what the shipped
    files use, so ``-r __ns:=/arm2`` keeps its parameters), ``/name`` and ``name``."""
    return (f'/**/{name}', f'/{name}', name)


def _normalise(document: dict[str, Any], source: str) -> dict[str, Any]:
    """Map every accepted section key to the bare node name."""
    out: dict[str, Any] = {}
    for key, value in document.items():
        bare = next((name for name in (PLANT_SECTION, CONTROLLER_SECTION)
                     if key in section_keys(name)), None)
        if bare is None:
            raise ValueError(f'{source}: unknown section {key!r}: expected '
                             f'{section_keys(PLANT_SECTION)[0]!r} and '
                             f'{section_keys(CONTROLLER_SECTION)[0]!r}')
        if bare in out:
            raise ValueError(f'{source}: node {bare!r} has two sections')
        out[bare] = value
    return out


def set_value(document: dict[str, Any], section: str, name: str, value: Any) -> None:
    """Set ``section.name`` in a params-file document, whichever key form it uses."""
    key = next((k for k in section_keys(section) if k in document), section_keys(section)[0])
    document.setdefault(key, {}).setdefault(ROS_PARAMETERS, {})[name] = value


def _section(document: dict[str, Any], name: str, source: str) -> dict[str, Any]:
    node = document.get(name, {}) or {}
    if not isinstance(node, dict):
        raise ValueError(f'{source}: section {name!r} must be a mapping')
    extra = set(node) - {ROS_PARAMETERS}
    if extra:
        raise ValueError(f'{source}: section {name!r} may only hold {ROS_PARAMETERS!r}, '
                         f'found {sorted(extra)}')
    values = node.get(ROS_PARAMETERS, {}) or {}
    if not isinstance(values, dict):
        raise ValueError(f'{source}: {name}.{ROS_PARAMETERS} must be a mapping')
    return dict(values)


def scenario_from_dict(document: dict[str, Any], source: str = 'scenario') -> Scenario:
    """Build a :class:`Scenario` from a params-file document (see the module docstring)."""
    document = _normalise(document, source)
    plant_values = _section(document, PLANT_SECTION, source)
    gain_values = _section(document, CONTROLLER_SECTION, source)
    plant_fields = set(PlantParameters.field_names())
    gain_fields = {f.name for f in dataclasses.fields(ControllerGains)}
    bad = (set(plant_values) - plant_fields - set(RUN_KEYS) - set(NODE_ONLY_KEYS)
           - set(REALISM_KEYS))
    if bad:
        raise ValueError(f'{source}: unknown {PLANT_SECTION} parameters {sorted(bad)}')
    for key in NODE_ONLY_KEYS:          # the plant node's own settings; no effect offline
        plant_values.pop(key, None)
    bad = set(gain_values) - gain_fields - set(CONTROLLER_NODE_ONLY_KEYS)
    if bad:
        raise ValueError(f'{source}: unknown {CONTROLLER_SECTION} parameters {sorted(bad)}')
    for key in CONTROLLER_NODE_ONLY_KEYS:
        gain_values.pop(key, None)
    run = {key: plant_values.pop(key) for key in RUN_KEYS if key in plant_values}
    realism = Realism.from_values({key: plant_values.pop(key) for key in REALISM_KEYS
                                   if key in plant_values})
    for key in ('duration', 'control_period', 'initial_hub_angle', 'disturbance_scale'):
        if key in run and isinstance(run[key], int) and not isinstance(run[key], bool):
            run[key] = float(run[key])
    plant = PlantParameters(**{k: float(v) if isinstance(v, int) and not isinstance(v, bool)
                               and k not in ('segments',) else v
                               for k, v in plant_values.items()})
    gains = ControllerGains(**gain_values)
    return Scenario(plant=plant, gains=gains, realism=realism, **run)


def parse_override(text: str) -> tuple[str, str, Any]:
    """``'timo_plant.tip_mass=3.0'`` → ``('timo_plant', 'tip_mass', 3.0)`` (YAML-typed value)."""
    key, sep, value = text.partition('=')
    section, dot, name = key.partition('.')
    if not sep or not dot or section not in (PLANT_SECTION, CONTROLLER_SECTION) or not name:
        raise ValueError(f'override {text!r} must look like {PLANT_SECTION}.<name>=<value> or '
                         f'{CONTROLLER_SECTION}.<name>=<value>')
    return section, name, yaml.safe_load(value)


def node_overrides(texts: tuple[str, ...] | list[str]) -> dict[str, dict[str, Any]]:
    """``section.name=value`` overrides grouped by node section, as ``-p name:=value`` for
    that node: ``{'timo_plant': {...}, 'timo_controller': {...}}`` (both keys always there)."""
    grouped: dict[str, dict[str, Any]] = {PLANT_SECTION: {}, CONTROLLER_SECTION: {}}
    for text in texts:
        section, name, value = parse_override(text)
        grouped[section][name] = value
    return grouped


def load_scenario(path: str | Path | None = None, overrides: tuple[str, ...] = ()) -> Scenario:
    """Read a scenario file (default: the paper's) and apply ``section.name=value`` overrides."""
    path = Path(path) if path is not None else PAPER_SCENARIO
    document = yaml.safe_load(path.read_text()) or {}
    if not isinstance(document, dict):
        raise ValueError(f'{path}: a scenario file must be a mapping of node sections')
    for text in overrides:
        section, name, value = parse_override(text)
        set_value(document, section, name, value)
    return scenario_from_dict(document, str(path))
