"""What ``timo calibrate`` tells its user (issue 24, parts 3 and 6): a misfit is never silent
(one line per channel, exit status 3 unless ``--accept-misfit``, ``calibration.json`` marked,
``report.md`` leading with it, and the shadow twin refusing it), the bag's namespace is said or
asked for, and Ctrl-C at any point leaves the output folder as it was or whole.

Independent truths: a bag recorded with a tip mass of 3 kg replayed by the paper's model
(2 kg) with only a bias free cannot be explained (the misfit is real, not a threshold's
accident); its residual RMS is recomputed here by replaying the bag with the fitted values;
the paper's own bag with a bias free is explained exactly; the namespaces are the ones the
bags were written with; the files of an earlier calibration are compared byte for byte.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from timo_analysis.analysis import BagWriter, write_run_bag
from timo_msgs_py import convert, layout
from timo_offline import calibration as cal
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import load_scenario

CHANNELS = layout.MEASUREMENT_FIELDS


def _main(*args: str) -> tuple[int, str, str]:
    """``timo ARGS`` in this process: (exit status, stdout, stderr)."""
    from timo_cli.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> dict[str, Path]:
    """0.1 s bags of the paper's closed loop: 'heavy' with a 3 kg tip mass (the model has 2),
    'own' with the paper's values, 'arm7' the same in namespace /arm7, and 'two' with a twin
    in /arm1 and one in /arm7."""
    root = tmp_path_factory.mktemp('bags')
    paper = run_compiled(load_scenario(overrides=('timo_plant.duration=0.1',)))
    out = {
        'heavy': write_run_bag(root / 'heavy', run_compiled(load_scenario(overrides=(
            'timo_plant.duration=0.1', 'timo_plant.tip_mass=3.0')))),
        'own': write_run_bag(root / 'own', paper),
        'arm7': write_run_bag(root / 'arm7', paper, namespace='/arm7'),
    }
    with BagWriter(root / 'two') as bag:
        for ns in ('/arm1', '/arm7'):
            for k in range(3):
                stamp = k * 500_000
                bag.write(f'{ns}/boundary_state', 'sensor_msgs/msg/JointState',
                          convert.measurement_to_cdr([0.0] * 10, stamp), stamp)
                bag.write(f'{ns}/command', 'sensor_msgs/msg/JointState',
                          convert.command_to_cdr([0.0] * 3, stamp), stamp)
    out['two'] = root / 'two'
    return out


@pytest.fixture(scope='module')
def misfit(bags, tmp_path_factory) -> dict:
    """``timo calibrate`` of the heavy bag with only bias_tip_slope free (figures drawn)."""
    out = tmp_path_factory.mktemp('misfit') / 'calibration'
    code, stdout, stderr = _main('calibrate', str(bags['heavy']), '--out', str(out),
                                 '--params', 'bias_tip_slope')
    return {'code': code, 'stdout': stdout, 'stderr': stderr, 'out': out,
            'document': json.loads((out / 'calibration.json').read_text())}


def _misfit_lines(stderr: str) -> dict[str, float]:
    """channel → factor of each ``timo calibrate: MISFIT`` line."""
    pattern = re.compile(r'^timo calibrate: MISFIT (\w+): residual RMS \S+( \S+)? is (\S+) × '
                         r"the data's noise level \S+( \S+)?: the model does not explain this "
                         r'channel$')
    found = {}
    for line in stderr.splitlines():
        if 'MISFIT' in line:
            match = pattern.match(line)
            assert match, line
            found[match.group(1)] = float(match.group(3))
    return found


# --- a misfit is never silent ----------------------------------------------------------------

def test_a_misfit_is_said_per_channel_and_exits_3(bags, misfit) -> None:
    """The heavy arm calibrated with only a bias free: exit status 3; calibration.json says
    "fit": "misfit" with the rule, and its residual RMS per channel is the RMS of the bag
    replayed here with the fitted values; the misfit channels are exactly those whose RMS is
    above 3 × the data-only noise level, with that ratio as factor; one MISFIT line each, the
    factor to its 2 digits; no parameter is "well"; report.md's first section is the
    misfit."""
    document, stderr = misfit['document'], misfit['stderr']
    assert misfit['code'] == cal.MISFIT_EXIT_CODE == 3, stderr
    assert document['fit'] == 'misfit' and '3 ×' in document['misfit_rule']
    scenario = load_scenario()
    recording = cal.load_recording(bags['heavy'], scenario)
    values = cal.scenario_values(scenario)
    values['bias_tip_slope'] = document['parameters']['timo_plant.bias_tip_slope']['estimate']
    predicted = cal.Replay(scenario, recording.rows).predict(values, recording)
    rms = np.sqrt(np.mean((recording.measurement - predicted)[recording.present] ** 2, axis=0))
    assert np.allclose(rms, [document['residual_rms'][c] for c in CHANNELS], rtol=1e-6)
    ratio = {c: rms[i] / document['data_noise'][c] for i, c in enumerate(CHANNELS)}
    assert set(document['misfit']) == {c for c in CHANNELS if ratio[c] > 3.0}
    assert 'tip_deflection' in document['misfit']          # what a payload changes first
    for channel, factor in document['misfit'].items():
        assert factor == pytest.approx(ratio[channel], rel=1e-6)
    said = _misfit_lines(stderr)
    assert set(said) == set(document['misfit'])
    for channel, factor in said.items():
        assert factor == pytest.approx(ratio[channel], rel=0.06)      # 2 digits
    assert 'exit status 3' in stderr and '--accept-misfit' in stderr
    constrained = [p['constrained'] for p in document['parameters'].values()]
    assert 'well' not in constrained and 'untrusted' in misfit['stdout']
    report = (misfit['out'] / 'report.md').read_text()
    sections = [line for line in report.splitlines() if line.startswith('## ')]
    assert sections[0].startswith('## MISFIT'), sections
    first = report.split(sections[1])[0]
    assert all(f'`{c}`' in first for c in document['misfit'])
    assert (misfit['out'] / 'residuals.png').is_file() and 'residuals.png' in report


def test_accept_misfit_exits_0_and_still_says_it(bags, misfit, tmp_path) -> None:
    """--accept-misfit: exit status 0, the same MISFIT lines (even with --quiet), the file
    still marked misfit; the help text documents status 3 and the option."""
    code, _, stderr = _main('calibrate', str(bags['heavy']), '--out', str(tmp_path / 'c'),
                            '--params', 'bias_tip_slope', '--no-plots', '--quiet',
                            '--accept-misfit')
    assert code == 0, stderr
    assert set(_misfit_lines(stderr)) == set(misfit['document']['misfit'])
    assert json.loads((tmp_path / 'c' / 'calibration.json').read_text())['fit'] == 'misfit'
    with pytest.raises(SystemExit), contextlib.redirect_stdout(io.StringIO()) as shown:
        from timo_cli.cli import main
        main(['calibrate', '--help'])
    text = ' '.join(shown.getvalue().split())
    assert '3 a misfit' in text and '--accept-misfit' in text and 'exit status' in text


def test_a_fit_the_model_explains_is_ok(bags, tmp_path) -> None:
    """The paper's own bag with a bias free: exit 0, "fit": "ok", no misfit channel, no
    MISFIT line, the bias "well", report.md without a misfit section; the inputs name the
    root namespace."""
    out = tmp_path / 'c'
    code, _, stderr = _main('calibrate', str(bags['own']), '--out', str(out), '--params',
                            'bias_tip_slope', '--no-plots')
    assert code == 0, stderr
    document = json.loads((out / 'calibration.json').read_text())
    assert document['fit'] == 'ok' and document['misfit'] == {} and 'MISFIT' not in stderr
    assert document['parameters']['timo_plant.bias_tip_slope']['constrained'] == 'well'
    assert 'MISFIT' not in (out / 'report.md').read_text()
    assert document['inputs'][0]['namespace'] == '/'


# --- the shadow refuses a misfit ---------------------------------------------------------------

def test_timo_shadow_refuses_a_misfit_calibration(bags, misfit, tmp_path) -> None:
    """timo shadow --calibration DIR of a misfit: exit 2, one line naming the file, every
    misfit channel and --accept-misfit; with --accept-misfit it runs (noted in shadow.json);
    a calibration.json written before "fit" existed is read as before; a "fit" that is
    neither 'ok' nor 'misfit' is refused."""
    bag, calibration = str(bags['heavy']), misfit['out']
    code, _, err = _main('shadow', bag, '--out', str(tmp_path / 's'), '--calibration',
                         str(calibration), '--no-plots')
    assert code == 2 and err.count('\n') == 1, err
    assert f'{calibration / "calibration.json"}: the calibration is marked' in err
    assert all(c in err for c in misfit['document']['misfit'])
    assert '--accept-misfit' in err and 'shadow_accept_misfit:=true' in err
    assert not (tmp_path / 's').exists()
    code, _, err = _main('shadow', bag, '--out', str(tmp_path / 's'), '--calibration',
                         str(calibration), '--no-plots', '--accept-misfit')
    assert code == 0, err
    notes = json.loads((tmp_path / 's' / 'shadow.json').read_text())['notes']
    assert any('marked "fit": "misfit"' in n for n in notes), notes
    old = tmp_path / 'old'
    shutil.copytree(calibration, old)
    document = dict(misfit['document'])
    for key in ('fit', 'misfit', 'misfit_rule'):
        del document[key]
    (old / 'calibration.json').write_text(json.dumps(document))
    code, _, err = _main('shadow', bag, '--out', str(tmp_path / 'o'), '--calibration',
                         str(old), '--no-plots')
    assert code == 0, err
    document['fit'] = 'perfect'
    (old / 'calibration.json').write_text(json.dumps(document))
    code, _, err = _main('shadow', bag, '--out', str(tmp_path / 'o'), '--calibration',
                         str(old), '--no-plots')
    assert code == 2 and "fit = 'perfect' is not known" in err, err


def test_the_shadow_parameter_that_accepts_a_misfit_is_declared(misfit) -> None:
    """shadow_accept_misfit is one of the plant node's parameters (a bool, false by default,
    with a description); the node's validation of a parameter set (build_configuration, run
    by its on-set callback) refuses a misfit calibration unless it is true, in mode shadow
    only."""
    from timo_sim_node import plant_node

    default, description, declared = plant_node.PARAMETERS['shadow_accept_misfit']
    assert default is False and declared is None and 'misfit' in description
    values = {name: entry[0] for name, entry in plant_node.PARAMETERS.items()}
    values.update(mode='shadow', shadow_calibration=str(misfit['out']))
    with pytest.raises(ValueError, match='marked "fit": "misfit"'):
        plant_node.build_configuration(values)
    plant_node.build_configuration({**values, 'shadow_accept_misfit': True})
    plant_node.build_configuration({**values, 'mode': 'lockstep'})


@pytest.fixture()
def domain(tmp_path: Path):
    from graph_support import graph_domain

    yield from graph_domain(tmp_path, stop_timeout=10.0)


@pytest.mark.ros
def test_the_shadow_node_refuses_a_misfit_calibration(misfit, domain) -> None:
    """A plant in mode shadow given the misfit calibration (shadow_calibration:=DIR, its
    calibrated.yaml as parameters): exits 2 with one line naming the file and
    shadow_accept_misfit:=true; with shadow_accept_misfit:=true it starts (the misfit logged
    as a note); setting shadow_accept_misfit back to false is refused with the reason and the
    running value stays true."""
    from graph_support import Probe, wait_for_text

    from timo_bringup.twin import executable, popen
    from timo_msgs_py import topics

    env, procs, tmp_path = domain
    calibration = misfit['out']
    cmd = executable('plant') + ['--ros-args', '--params-file',
                                 str(calibration / 'calibrated.yaml'), '-r', '__ns:=/shadow',
                                 '-p', 'mode:=shadow', '-p', f'shadow_calibration:={calibration}']
    log = tmp_path / 'refused.log'
    proc = popen(cmd, open(log, 'w'), env)
    procs.append(proc)
    assert proc.wait(timeout=60) == 2
    text = log.read_text()
    assert f'{calibration / "calibration.json"}: the calibration is marked' in text, text
    assert 'shadow_accept_misfit:=true' in text and 'Traceback' not in text
    log = tmp_path / 'accepted.log'
    proc = popen(cmd + ['-p', 'shadow_accept_misfit:=true'], open(log, 'w'), env)
    procs.append(proc)
    assert wait_for_text(log, 'shadow plant: N = ', 60.0, proc), log.read_text()
    assert 'is marked "fit": "misfit", used as shadow_accept_misfit asked' in log.read_text()
    probe = Probe('/shadow')
    try:
        refused = probe.set_parameter(topics.PLANT_NODE, 'shadow_accept_misfit', False)
        assert not refused.successful and 'marked "fit": "misfit"' in refused.reason
        assert probe.get_parameter(topics.PLANT_NODE, 'shadow_accept_misfit') is True
    finally:
        probe.destroy()


# --- which twin of a bag ------------------------------------------------------------------------

def test_the_namespace_is_said_or_asked_for(bags, tmp_path) -> None:
    """A bag whose only twin is in /arm7, without --namespace: calibrated against it, one
    line saying so (even with --quiet) and the namespace in calibration.json's inputs; a bag
    with twins in /arm1 and /arm7 and no --namespace, or --namespace /arm2 on the /arm7 bag:
    one line, exit 2, nothing written."""
    bag = bags['arm7']
    code, _, err = _main('calibrate', str(bag), '--out', str(tmp_path / 'c'), '--params',
                         'bias_tip_slope', '--no-plots', '--quiet')
    assert code == 0, err
    assert f"timo calibrate: {bag}: the twin in /arm7 (the bag's only namespace)" in err
    entry = json.loads((tmp_path / 'c' / 'calibration.json').read_text())['inputs'][0]
    assert entry['namespace'] == '/arm7' and entry['topic'] == 'command'
    code, _, err = _main('calibrate', str(bags['two']), '--out', str(tmp_path / 'x'))
    assert code == 2 and err.count('\n') == 1, err
    assert 'holds 2 twins (/arm1, /arm7): choose one with --namespace' in err
    code, _, err = _main('calibrate', str(bag), '--out', str(tmp_path / 'x'), '--namespace',
                         'arm2')
    assert code == 2 and err.count('\n') == 1, err
    assert 'has no twin in /arm2' in err and 'its namespaces: /arm7' in err
    assert not (tmp_path / 'x').exists()


# --- Ctrl-C: the output appears whole or not at all ---------------------------------------------

#: Runs ``timo calibrate`` as its own process with two test-only hooks, both in this script
#: (nothing in the product): Figure.savefig sends the process SIGINT when the figure
#: INTERRUPT_AT is saved (as a Ctrl-C while the figures are drawn), and an object of
#: __main__ sends it again when the interpreter tears the modules down (after CPython has put
#: SIGINT back to its default action: a second Ctrl-C while the process ends).
_HOOKED = '''
import os, signal, sys
import matplotlib
matplotlib.use('Agg')
from matplotlib.figure import Figure
original = Figure.savefig
def savefig(self, target, *args, **kwargs):
    if os.path.basename(str(target)) == os.environ.get('INTERRUPT_AT'):
        os.kill(os.getpid(), signal.SIGINT)
    return original(self, target, *args, **kwargs)
Figure.savefig = savefig
class Late:
    # what it calls bound now: the module's globals are gone by the time it runs
    def __del__(self, kill=os.kill, pid=os.getpid(), number=signal.SIGINT):
        kill(pid, number)
late = Late()
from timo_cli.cli import main
sys.argv = ['timo', *sys.argv[1:]]
sys.exit(main())
'''


def _hooked(*args: str, interrupt_at: str = '') -> subprocess.CompletedProcess:
    env = dict(os.environ, INTERRUPT_AT=interrupt_at)
    return subprocess.run([sys.executable, '-c', _HOOKED, *args], capture_output=True,
                          text=True, timeout=300, env=env)


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_ctrl_c_while_the_figures_are_drawn_leaves_nothing(bags, tmp_path) -> None:
    """Ctrl-C while the second figure is saved (after its 'drawing figure 2' line), and again
    while the process ends: exit status 130 and the "interrupted" line; --out does not exist
    and nothing of it is left beside it (the hidden staging folder removed)."""
    out = tmp_path / 'fresh'
    done = _hooked('calibrate', str(bags['own']), '--out', str(out), '--params',
                   'bias_tip_slope', interrupt_at='residuals.png')
    assert done.returncode == 130, done.stderr
    assert 'timo calibrate: drawing figure 2 of 4: residuals.png' in done.stderr
    assert done.stderr.rstrip().endswith('timo calibrate: interrupted'), done.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_ctrl_c_with_overwrite_keeps_the_earlier_calibration(bags, misfit, tmp_path) -> None:
    """--overwrite over an earlier calibration, Ctrl-C at the last figure: exit 130, every
    earlier file byte for byte as it was and no new one; without a Ctrl-C there (one while the
    process ends only) the same run replaces it whole: exit 0, the new calibration's files,
    the earlier output it does not write again (a holdout figure) removed, a file of the
    user's kept, and no staging folder."""
    out = tmp_path / 'calibration'
    shutil.copytree(misfit['out'], out)
    (out / 'notes.txt').write_text('mine')
    (out / 'holdout_measured_vs_predicted.png').write_bytes(b'an earlier holdout figure')
    before = _snapshot(out)
    args = ('calibrate', str(bags['own']), '--out', str(out), '--params', 'bias_tip_slope',
            '--overwrite')
    done = _hooked(*args, interrupt_at='correlation.png')
    assert done.returncode == 130, done.stderr
    assert 'timo calibrate: interrupted' in done.stderr
    assert _snapshot(out) == before and sorted(p.name for p in tmp_path.iterdir()) == [
        'calibration']
    done = _hooked(*args)
    assert done.returncode == 0, done.stderr
    after = _snapshot(out)
    assert set(after) == set(before) - {'holdout_measured_vs_predicted.png'}
    assert after['notes.txt'] == b'mine'
    document = json.loads(after['calibration.json'])
    assert document['fit'] == 'ok' and document['bags'] == [str(bags['own'])]
    assert after['report.md'] != before['report.md']
    assert all(after[name] != before[name] for name in after if name.endswith('.png'))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['calibration']
    assert not math.isnan(document['parameters']['timo_plant.bias_tip_slope']['estimate'])
