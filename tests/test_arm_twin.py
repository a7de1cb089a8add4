"""The twin of an arm end to end (issue 20): ``timo calibrate`` on a short recorded run of a
hidden arm, then ``timo shadow --calibration DIR`` on other runs of that arm.

What it proves: the two halves work as one product through their command lines and files
alone.  The calibration's output directory is all the shadow needs (``calibrated.yaml`` the
model, with the fitted biases; ``calibration.json`` the noise, which ``calibrated.yaml`` does
not carry); with it the shadow stays quiet on a held-out healthy run of the arm (another noise
seed and another manoeuvre than the one fitted) and flags a payload within 0.5 s of the event
and not before it.  The paper's values with the same noise alarm on the same healthy run, so
the quiet run is the calibration's doing, not a blunt test.

The arm is ``config/truth_arm.yaml`` (the twin with hidden parameters, 2 ms actuator lags,
noise, three biases, two quantised channels), the bags are written offline
(``write_run_bag``, the bag the graph records bit for bit): the ROS paths are covered by
tests/test_calibration.py (a run recorded over ROS) and tests/test_shadow_graph.py (the node).
The 60 s, ten-seed figures are bench/calibrate.py's.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from timo_analysis.analysis import write_run_bag
from timo_cli.cli import main as timo
from timo_msgs_py import layout
from timo_offline import calibration as cal
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import CONFIG_DIR, load_scenario

TRUTH_ARM = CONFIG_DIR / 'truth_arm.yaml'
EVENT_T = 5.0


def _arm(duration: float, seed: int, *extra: str):
    return load_scenario(TRUTH_ARM, (f'timo_plant.duration={duration!r}',
                                     f'timo_plant.noise_seed={seed}', *extra))


@pytest.fixture(scope='module')
def arm_bags(tmp_path_factory) -> dict[str, Path]:
    """Three runs of the hidden arm as bags: 2 s to fit (seed 1, θd = π/3); 8 s healthy,
    held out (seed 2, θd = 0.9 rad: the shadow tests the 4 s after its settle time); 6 s with
    a payload (tip_mass + 1 kg, tip_inertia + 0.05 kg m²) at 5 s (seed 3)."""
    root = tmp_path_factory.mktemp('arm')
    truth = _arm(1.0, 1).plant
    payload = (f'timo_plant.events=t={EVENT_T} tip_mass={truth.tip_mass + 1.0!r} '
               f'tip_inertia={truth.tip_inertia + 0.05!r}')
    runs = {'fit': _arm(2.0, 1),
            'healthy': _arm(8.0, 2, 'timo_controller.theta_desired=0.9'),
            'payload': _arm(6.0, 3, payload)}
    return {name: write_run_bag(root / name, run_compiled(s)) for name, s in runs.items()}


def test_calibrated_shadow_is_quiet_on_a_healthy_run_and_flags_a_payload(
        arm_bags, tmp_path, capsys) -> None:
    """calibrate (the seven and a bias per channel) → shadow with the output directory: the
    held-out healthy run has no alarm (exit 0 with --fail-on-alarm) and every residual
    within 1.2 of its band; the payload run alarms first within 0.5 s after the event and
    never before (exit 3); the model and noise are the directory's; the prior with the same
    noise alarms on the healthy run (and shadow.json notes that the model is not the
    calibrated one)."""
    out = tmp_path / 'calibration'
    assert timo(['calibrate', str(arm_bags['fit']), '--out', str(out), '--quiet', '--no-plots',
                 '--params', ','.join(cal.PHYSICAL_KEYS + cal.BIAS_KEYS)]) == 0
    calibration = json.loads((out / 'calibration.json').read_text())

    def shadow(bag: str, name: str, *extra: str) -> tuple[int, dict]:
        code = timo(['shadow', str(arm_bags[bag]), '--out', str(tmp_path / name),
                     '--no-plots', '--fail-on-alarm', *extra])
        capsys.readouterr()
        return code, json.loads((tmp_path / name / 'shadow.json').read_text())

    code, healthy = shadow('healthy', 'healthy', '--calibration', str(out))
    assert healthy['alarms'] == [] and code == 0, healthy['alarms'][:3]
    assert healthy['rows_tested'] >= 7999                     # 8 s − the 4 s settle time
    assert healthy['scenario'] == str(out / 'calibrated.yaml')
    assert healthy['noise_sigma'] == pytest.approx(calibration['noise_sigma'], rel=1e-12)
    ratio = {n: healthy['residual_rms'][n] / healthy['innovation_std'][n]
             for n in layout.MEASUREMENT_FIELDS}
    assert max(ratio.values()) < 1.2, ratio

    code, payload = shadow('payload', 'payload', '--calibration', str(out))
    first = payload['first_alarm_t']
    assert code == 3 and first is not None and EVENT_T <= first <= EVENT_T + 0.5, first
    assert all(a['t'] >= EVENT_T for a in payload['alarms'])

    code, prior = shadow('healthy', 'prior', '--scenario', str(CONFIG_DIR / 'paper_scenario.yaml'),
                         '--calibration', str(out / 'calibration.json'))
    assert code == 3 and prior['alarms'], 'the paper\'s values should not pass as the arm'
    assert any('the model is not the one' in note and 'tip_mass = 2.0' in note
               for note in prior['notes']), prior['notes']


def test_a_calibration_directory_is_one_model(arm_bags, tmp_path, capsys) -> None:
    """--calibration DIR with --scenario too (two models), or a directory that is not a
    calibration's: exit 2 and one line naming both; a directory whose calibrated.yaml is not
    its calibration.json's model (the node's case: shadow_calibration:=DIR with another
    params file) names the first parameters that differ."""
    out = tmp_path / 'calibration'
    out.mkdir()
    noise = {name: 1e-3 for name in layout.MEASUREMENT_FIELDS}
    (out / 'calibration.json').write_text(json.dumps({
        'parameters': {'timo_plant.tip_mass': {'estimate': 1.9}}, 'noise_sigma': noise}))
    bag = str(arm_bags['fit'])
    cases = [
        (['--calibration', str(out), '--scenario', str(TRUTH_ARM)], 'both give the model'),
        (['--calibration', str(tmp_path)],
         'a directory without calibrated.yaml and calibration.json'),
        (['--calibration', str(out)], 'a directory without calibrated.yaml'),
    ]
    for extra, text in cases:
        assert timo(['shadow', bag, '--out', str(tmp_path / 'x'), *extra]) == 2
        err = capsys.readouterr().err
        assert text in err and err.count('\n') == 1, err
    (out / 'calibrated.yaml').write_text(TRUTH_ARM.read_text())       # tip_mass 1.95338
    assert timo(['shadow', bag, '--out', str(tmp_path / 'x'), '--calibration', str(out)]) == 2
    err = capsys.readouterr().err
    assert "the model is not this calibration's: tip_mass = 1.95338 (calibration: 1.9)" in err
    assert err.count('\n') == 1, err
