"""``timo controller``: the controller plug-ins (``list``) and a conformance check of one
(``check SPEC``), as Gymnasium's ``check_env`` is for environments."""
from __future__ import annotations

import argparse
import sys
import time


def add_controller_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'controller', help='list the controller plug-ins, check one',
        description='Controller plug-ins (timo_controller_node.plugins).')
    verbs = parser.add_subparsers(title='commands', metavar='<command>')
    listing = verbs.add_parser('list', help='the controllers named by the entry-point group '
                               'timo.controllers')
    listing.set_defaults(func=_list)
    check = verbs.add_parser(
        'check', help='check a plug-in: API, finite outputs, no shared state, determinism, '
        'compiled against Python, cost per period',
        description='Check a controller plug-in on the paper scenario (a short run): one line '
        'per finding (ok, WARN, FAIL); exit 0 when nothing failed, 1 otherwise.')
    check.add_argument('spec', metavar='SPEC',
                       help='a short name, package.module:Class or path/to/file.py:Class')
    check.add_argument('--duration', type=float, default=0.5, metavar='S',
                       help='simulated seconds of the paper scenario run (default 0.5)')
    check.add_argument('--set', dest='overrides', action='append', default=[],
                       metavar='SECTION.NAME=VALUE', help='override a scenario value '
                       '(e.g. a parameter of the plug-in: timo_controller.kp=5.0)')
    check.set_defaults(func=_check)
    parser.set_defaults(func=lambda args: (parser.print_help(sys.stderr), 2)[1])


def _list(args: argparse.Namespace) -> int:
    from timo_controller_node import plugins
    for name, target in sorted(plugins.available_controllers().items()):
        print(f'{name:14s} {target}')
    return 0


def _check(args: argparse.Namespace) -> int:
    findings = check_controller(args.spec, args.duration, tuple(args.overrides))
    for level, topic, text in findings:
        print(f'{level:4s} {topic}: {text}')
    return 1 if any(level == 'FAIL' for level, _, _ in findings) else 0


def _equal(a, b) -> bool:
    import numpy as np
    if a.dtype.kind == 'f':
        return a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))
    return bool(np.array_equal(a, b))


def _max_difference(a: dict, b: dict) -> tuple[str, float]:
    import numpy as np
    worst = ('', 0.0)
    for name, value in a.items():
        other = b.get(name)
        if other is None or value.dtype.kind != 'f' or value.shape != other.shape:
            continue
        with np.errstate(invalid='ignore'):
            diff = np.abs(value - other)
        diff = diff[np.isfinite(diff)]
        if diff.size and float(diff.max()) > worst[1]:
            worst = (name, float(diff.max()))
    return worst


def check_controller(spec: str, duration: float = 0.5, overrides: tuple[str, ...] = ()
                     ) -> list[tuple[str, str, str]]:
    """The findings ``(level, topic, text)`` of the conformance check of plug-in ``spec``
    (level ``ok``, ``WARN`` or ``FAIL``)."""
    import numpy as np

    from timo_controller_node import plugins
    from timo_offline.closed_loop import ControllerFailed, Diverged, run_scenario
    from timo_offline.scenario import load_scenario

    findings: list[tuple[str, str, str]] = []
    try:
        cls = plugins.load_controller(spec)
    except plugins.PluginError as error:
        return [('FAIL', 'load', str(error))]
    specs = plugins.parameter_specs(cls, spec)
    findings.append(('ok', 'load', f'{cls.__module__}.{cls.__qualname__}: step'
                     + ''.join(f', {m}' for m in ('reset', 'state')
                               if callable(getattr(cls, m, None)))
                     + f'; {len(specs)} parameters'
                     + (' ' + ', '.join(f'{n} = {p.default:g}' for n, p in specs.items())
                        if specs else '')))
    try:
        scenario = load_scenario(None, (f'timo_controller.controller={spec}',
                                        f'timo_plant.duration={float(duration)!r}',
                                        *overrides))
    except ValueError as error:
        return [*findings, ('FAIL', 'scenario', str(error))]

    # API: one instance answers a measurement with 3 finite floats, state() a mapping
    try:
        controller = scenario.make_controller()
        command = controller.checked_step(0.0, np.zeros(10))
        state = controller.state(0.0)
        findings.append(('ok', 'api', f'step(0, zeros(10)) = {command}; state() has '
                         f'{len(state)} entries'))
    except (plugins.PluginError, plugins.ControllerFault, ValueError) as error:
        return [*findings, ('FAIL', 'api', str(error))]

    # finite outputs on the paper scenario, and the cost per period of the Python step
    runs = []
    for _ in range(2):
        try:
            start = time.perf_counter()
            runs.append(run_scenario(scenario))
            seconds = time.perf_counter() - start
        except ControllerFailed as failed:
            return [*findings, ('FAIL', 'paper scenario', str(failed))]
        except Diverged as diverged:
            return [*findings, ('FAIL', 'paper scenario', f'the closed loop {diverged.reason}')]
    findings.append(('ok', 'paper scenario', f'{scenario.periods} periods of Tc = '
                     f'{scenario.control_period:g} s, every command finite'))
    measurements = runs[0]['measurement']
    fresh = scenario.make_controller()
    start = time.perf_counter()
    for k, y in enumerate(measurements):
        fresh.step(k * scenario.control_period, y)
    per_period = (time.perf_counter() - start) / len(measurements)
    findings.append(('ok', 'cost', f'{per_period * 1e6:.2f} µs per period for step (Python; '
                     f'the loop with the plant: {seconds / len(measurements) * 1e6:.1f} µs); '
                     f'Tc = {scenario.control_period * 1e6:g} µs'
                     + ('' if per_period < scenario.control_period else
                        ': slower than the period, a real-time twin would miss periods')))

    # determinism: the same run twice, bit for bit
    different = [name for name in runs[0] if not _equal(runs[0][name], runs[1][name])]
    findings.append(('FAIL', 'determinism', f'the same run twice differs in {different}')
                    if different else ('ok', 'determinism', 'the same run twice is the same '
                                       'bit for bit'))

    # no state shared between two instances: A and B interleaved on different inputs, A equal
    # to a third instance run alone on A's inputs
    a, b, alone = (scenario.make_controller() for _ in range(3))
    other = measurements[::-1]
    shared = None
    for k, (y, z) in enumerate(zip(measurements, other, strict=True)):
        t = k * scenario.control_period
        out_a = a.step(t, y)
        b.step(t, z)
        if out_a != alone.step(t, y):
            shared = k
            break
    findings.append(('FAIL', 'instances', f'two instances share state: an instance run beside '
                     f'another answers differently from one run alone (period {shared})')
                    if shared is not None else
                    ('ok', 'instances', 'two instances share no state'))

    # reset: back to the start
    a.reset()
    again = scenario.make_controller()
    if any(a.step(k * scenario.control_period, y) != again.step(k * scenario.control_period, y)
           for k, y in enumerate(measurements[:200])):
        findings.append(('FAIL', 'reset', 'after reset() the instance answers differently '
                         'from a new one'))
    else:
        findings.append(('ok', 'reset', 'after reset() it answers as a new instance'))

    # compiled against Python
    if getattr(cls, 'compiled', None) is None:
        findings.append(('WARN', 'compiled', 'no compiled form: sweeps and timo compare run '
                         'the Python loop'))
    else:
        from timo_offline.batch_loop import run_compiled
        try:
            compiled = run_compiled(scenario)
            start = time.perf_counter()
            run_compiled(scenario)
            compiled_s = time.perf_counter() - start
        except (ControllerFailed, Diverged, plugins.ControllerFault,
                plugins.PluginError) as error:
            findings.append(('FAIL', 'compiled', f'the compiled run failed: {error}'))
        else:
            different = [name for name in runs[0] if name in compiled
                         and not _equal(runs[0][name], compiled[name])]
            if different:
                name, value = _max_difference(runs[0], compiled)
                findings.append(('FAIL', 'compiled', f'compiled and Python runs differ in '
                                 f'{different}: max |difference| {value:.3g} (in {name})'))
            else:
                findings.append(('ok', 'compiled', 'compiled and Python runs are the same bit '
                                 f'for bit; {compiled_s / len(measurements) * 1e6:.2f} µs per '
                                 'period with the plant'))
    return findings
