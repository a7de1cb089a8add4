"""Each built-in controller (paper, zero, pd, pd_boundary, lqg) gives the same bits in every
path over the paper's run (issue 25, part 6): the compiled batch loop
(``batch_loop.run_compiled``), ``timo sim --controller X --loop python`` (the Python loop),
and the ROS graph as ``timo twin`` starts it with ``--record`` in both layouts.

Oracle: the compiled batch loop's record of the same scenario (the paper scenario, 19 s,
38000 periods, with only the controller changed).  Each bag (read by the analysis reader)
must hold its boundary_state and command equal to the record's measurement and (u, γ1, γ2)
on every stamp (np.array_equal), the stamps being the record's; the .npz of ``timo sim``
must equal the record array for array.  Real processes over DDS, lock-step (the default);
nothing mocked.  The composed runs name the controller with ``--controller X``, the
processes runs with ``--set timo_controller.controller=X``: both spellings a user has.

What runs, and why (measured on the 2-vCPU VM, 2026-12-25): a 19 s composed run costs 7-11 s
a controller (lqg, whose Python step is the slowest, 16 s); a processes run costs ~12 s of
start, drain and stop plus the run: 58 s for a whole paper or lqg run (~840 periods/s), 15.6 s
for a 2 s run; the Python loop in this process 1.2 s a built-in (lqg 6 s), the compiled loop
< 1 s.  Ten whole ROS runs (~230 s) are beyond the module's ~3 min budget, and so was the
module with lqg's whole processes run in it (227 s beside another suite's CPU hogs), so:

* the compiled loop, ``timo sim`` (in this process, ``timo_cli.cli.main``) and the composed
  layout: every built-in over the whole run (38001 stamps);
* the processes layout: every built-in over 2 s (4001 stamps).  What that layout changes
  (the controller in its own process, its parameters from a params file, DDS between the
  nodes) shows from the first stamp: lqg's design made with another BLAS thread count there
  differed at row 0.  The paper's whole run in the processes layout is test_graph.py's
  ``test_lockstep_paper_scenario_equals_the_in_process_loop`` (38000 periods, a probe).

The whole module: 179 s at a load average of 5-6 (another suite's two CPU hogs running).
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from graph_support import graph_domain
from twin_paths import assert_bag_equals_record, timo_twin

from timo_cli.cli import main
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import load_scenario

pytestmark = pytest.mark.ros

BUILTINS = ('paper', 'zero', 'pd', 'pd_boundary', 'lqg')
WHOLE = 19.0                                    # s: the paper scenario's duration
SHORT = 2.0                                     # s: a processes run
PERIOD = 5e-4


def _overrides(controller: str, duration: float) -> tuple[str, ...]:
    extra = () if duration == WHOLE else (f'timo_plant.duration={duration!r}',)
    return (f'timo_controller.controller={controller}', *extra)


@functools.cache
def compiled(controller: str, duration: float = WHOLE) -> dict:
    """The oracle: the compiled batch loop's record of the paper scenario with ``controller``
    (computed once for the module)."""
    record = run_compiled(load_scenario(None, _overrides(controller, duration)))
    assert str(record['controller']) == controller
    return record


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


def test_the_builtins_are_different_runs() -> None:
    """The oracle discriminates: no two built-ins give the same commands, and every run is
    the whole one (38001 stamps, 19 s)."""
    records = {name: compiled(name) for name in BUILTINS}
    for name, record in records.items():
        assert record['t'].shape == (38001,) and record['t'][-1] == pytest.approx(WHOLE)
        assert np.all(np.isfinite(record['measurement'])), name
    names = list(BUILTINS)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert not np.array_equal(records[a]['gamma1'], records[b]['gamma1']), (a, b)


def test_the_lqg_design_does_not_depend_on_the_callers_blas_threads() -> None:
    """The design (two Riccati equations, dense LAPACK) is the same bits whether its caller
    runs one OpenBLAS thread (the twin's processes) or two (timo sim, a test): without the
    design's own limit, H and F differed by up to 7.5e-7 and lqg's bag left the compiled run
    at the first stamp."""
    from threadpoolctl import threadpool_limits

    from timo_offline import lqg

    key = lqg._lqg_key({}, PERIOD)
    with threadpool_limits(limits=2, user_api='blas'):
        two = lqg._design.__wrapped__(key)
    with threadpool_limits(limits=1, user_api='blas'):
        one = lqg._design.__wrapped__(key)
    assert np.array_equal(one.vector, two.vector)


@pytest.mark.slow
@pytest.mark.parametrize('controller', BUILTINS)
def test_timo_sim_python_loop_equals_the_compiled_loop(controller, tmp_path) -> None:
    """`timo sim --controller X --loop python --out run.npz` over the whole run writes the
    compiled loop's record, every array bit for bit (NaN where the record has NaN)."""
    out = tmp_path / 'run.npz'
    assert main(['sim', '--controller', controller, '--loop', 'python', '--quiet',
                 '--out', str(out)]) == 0
    reference = compiled(controller)
    with np.load(out) as run:
        assert sorted(run.files) == sorted(reference), set(run.files) ^ set(reference)
        for name in run.files:
            got, want = run[name], np.asarray(reference[name])
            assert got.shape == want.shape, name
            nan = got.dtype.kind == 'f'              # no controller_state: NaN in both
            assert np.array_equal(got, want, equal_nan=nan), name


@pytest.mark.slow
@pytest.mark.parametrize('controller', BUILTINS)
def test_composed_twin_records_the_compiled_run(domain, controller) -> None:
    """`timo twin --controller X --record BAG` (composed, lock-step) over the whole paper run:
    the bag's 38001 measurements and commands are the compiled loop's."""
    env, _, tmp_path = domain
    bag = tmp_path / 'bag'
    proc = timo_twin(env, tmp_path, 'composed', '--controller', controller,
                     '--record', str(bag))
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert_bag_equals_record(bag, compiled(controller), 38000)


@pytest.mark.slow
@pytest.mark.parametrize('controller', BUILTINS)
def test_processes_twin_records_the_compiled_run(domain, controller) -> None:
    """`timo twin --layout processes --set timo_controller.controller=X --record BAG`: the
    bag's 4001 measurements and commands are the compiled loop's over 2 s (the module
    docstring says why not the whole run)."""
    env, _, tmp_path = domain
    duration = SHORT
    bag = tmp_path / 'bag'
    sets = [a for o in _overrides(controller, duration) for a in ('--set', o)]
    proc = timo_twin(env, tmp_path, 'processes', *sets, '--record', str(bag))
    assert proc.returncode == 0, proc.stderr[-3000:] + proc.stdout[-2000:]
    periods = round(duration / PERIOD)
    assert_bag_equals_record(bag, compiled(controller, duration), periods)
