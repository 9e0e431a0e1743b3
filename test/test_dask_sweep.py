"""A sweep on a Dask cluster: a local scheduler and two worker processes started here run
the cells; the CSV, resuming and failures are those of the local pool."""
import io
import os
import pathlib
import sys
import time

import pytest

from wasser_eval import sweep
from wasser_eval.sweep import Grid, read_rows, run_sweep
from wasser_sim.launch import ProcessGroup

HERE = pathlib.Path(__file__).resolve().parent
STEPS = 15


def tiny_grid(**changes) -> Grid:
    axes = dict(tasks=['rendezvous', 'formation'], controllers=['wasserstein'], noises=[0.05],
                robots=[3], seeds=[0, 1], base=dict(steps=STEPS))
    axes.update(changes)
    return Grid(**axes)


def crash_on_seed_one(overrides, run_dir=None):
    """Module level: a worker imports this module (test/ is on its PYTHONPATH)."""
    if overrides['seed'] == 1:
        raise RuntimeError('boom on seed 1')
    return sweep.run_reference_cell(overrides, run_dir)


@pytest.fixture(scope='module')
def cluster(tmp_path_factory):
    """``dask scheduler`` and two ``dask worker`` processes; yields the scheduler file."""
    tmp = tmp_path_factory.mktemp('dask')
    scheduler_file = tmp / 'scheduler.json'
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(HERE), *sys.path])
    group = ProcessGroup(env=env, log_dir=str(tmp / 'logs'), grace_s=5.0)
    dask = [sys.executable, '-m', 'distributed.cli.dask_scheduler']
    try:
        group.start('scheduler', [*dask, '--host', '127.0.0.1', '--port', '0',
                                  '--no-dashboard', '--scheduler-file', str(scheduler_file)])
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() and time.monotonic() < deadline:
            assert not group.dead(), group.log_tail(group.procs[0])
            time.sleep(0.1)
        assert scheduler_file.exists(), group.log_tail(group.procs[0])
        for k in range(2):
            group.start(f'worker_{k}', [sys.executable, '-m', 'distributed.cli.dask_worker',
                                        '--scheduler-file', str(scheduler_file),
                                        '--nthreads', '1', '--no-nanny', '--no-dashboard',
                                        '--name', f'w{k}'])
        client = sweep.dask_client(str(scheduler_file))
        try:
            client.wait_for_workers(2, timeout=60)
        finally:
            client.close()
        yield str(scheduler_file)
    finally:
        group.stop()


@pytest.mark.timeout(300)
def test_a_dask_sweep_writes_the_local_pools_csv_and_resumes(cluster, tmp_path):
    local, remote = tmp_path / 'local', tmp_path / 'dask'
    expected = run_sweep(tiny_grid(), str(local), in_process=True, progress=False)
    stream = io.StringIO()
    first = run_sweep(tiny_grid(seeds=[0]), str(remote), dask=cluster, stream=stream)
    assert 'Dask scheduler tcp://127.0.0.1:' in stream.getvalue()
    assert ', 2 workers' in stream.getvalue() and '2/2 cells' in stream.getvalue()
    assert len(first) == 2 and not first.failures
    before = (remote / 'sweep.csv').read_bytes()
    # More seeds into the same folder: only the new cells run; the old rows stay.
    rows = run_sweep(tiny_grid(), str(remote), dask=cluster, progress=False)
    after = (remote / 'sweep.csv').read_bytes()
    assert after.startswith(before) and len(after.splitlines()) == 1 + 4
    assert (local / 'sweep.csv').read_bytes().splitlines()[0] == after.splitlines()[0]

    def scores(rs):
        return {r['key']: {k: v for k, v in r.items() if k != 'wall_s'} for r in rs}
    # The reference runner is deterministic: the cluster's scores are the pool's.
    assert scores(rows) == scores(expected)
    assert scores(read_rows(str(remote / 'sweep.csv'))) == scores(expected)
    again = run_sweep(tiny_grid(), str(remote), dask=cluster, progress=False)
    assert (remote / 'sweep.csv').read_bytes() == after and scores(again) == scores(expected)


@pytest.mark.timeout(300)
def test_a_failing_cell_on_the_cluster_goes_to_failures(cluster, tmp_path):
    grid = tiny_grid(tasks=['rendezvous'])
    rows = run_sweep(grid, str(tmp_path), dask=cluster, progress=False,
                     run_cell=crash_on_seed_one)
    assert [r['seed'] for r in rows] == [0]
    failures = read_rows(str(tmp_path / 'failures.csv'))
    assert [f['seed'] for f in failures] == [1]
    assert failures[0]['error'] == 'RuntimeError: boom on seed 1'
    assert 'crash_on_seed_one' in failures[0]['traceback']


@pytest.mark.timeout(300)
def test_the_command_line_takes_a_scheduler(cluster, tmp_path, capsys):
    argv = ['--tasks', 'rendezvous', '--robots', '3', '--seeds', '0', '--steps', str(STEPS),
            '--no-progress', '--out', str(tmp_path), '--dask', cluster]
    assert sweep.main(argv) == 0
    assert 'on the Dask cluster' in capsys.readouterr().err
    assert len(read_rows(str(tmp_path / 'sweep.csv'))) == 1


def test_no_scheduler_is_an_error_that_names_the_address():
    with pytest.raises(ValueError, match='tcp://127.0.0.1:9: no Dask scheduler answers'):
        sweep.dask_client('tcp://127.0.0.1:9', timeout_s=2)
