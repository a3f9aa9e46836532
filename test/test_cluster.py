"""Batch work on a Dask cluster, a killed study resumed, and replay_bag --compare over a fleet."""

import contextlib
import json
import os
from pathlib import Path
import signal
import socket
import subprocess
import sys
import time

import distributed
from manip_observer.cli import replay_bag, run_experiment
from manip_observer.offline.closed_loop import Setup
from manip_observer.offline.fleet import overall_ranking
from manip_observer.offline.pool import Cluster, map_tasks, STORE_NAME, task_id, TaskStore
import pytest

ROOT = Path(__file__).resolve().parent.parent
BAGS = ROOT / 'bags'
#: a sweep small enough for a test: 3 estimators, 2 gains (those the checks refuse not run)
SWEEP = ['--study', 'sweep', '--estimators', 'observer', 'filtered_diff', 'kalman',
         '--points', '2', '--no-figures', '--quiet', '--duration', '1.5', '--seeds', '2']
#: the same with longer runs and more seeds: a study still running when it is interrupted
LONGER = SWEEP[:-4] + ['--duration', '3', '--seeds', '6']
#: s, the longest any wait on a process or a cluster may take
DEADLINE = 90.0


def wall_clock_free(value):
    """Return ``value`` without its wall-clock figures (run times differ from run to run)."""
    if isinstance(value, dict):
        return {k: wall_clock_free(v) for k, v in value.items()
                if not k.startswith('run_seconds') and k not in ('total_seconds', 'seconds')}
    if isinstance(value, list):
        return [wall_clock_free(v) for v in value]
    return value


def metrics(folder: Path) -> dict:
    return wall_clock_free(json.loads((folder / 'metrics.json').read_text()))


def run_cli(argv) -> int:
    return run_experiment.main([str(a) for a in argv])


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """Return the metrics of the sweeps :data:`SWEEP` and :data:`LONGER` run with --jobs 1."""
    out = {}
    for name, args in (('sweep', SWEEP), ('longer', LONGER)):
        folder = tmp_path_factory.mktemp(f'jobs1_{name}')
        assert run_cli(['--out', folder, *args, '--jobs', '1']) == 0
        out[name] = metrics(folder)
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _env() -> dict:
    # the workers import this checkout's package, wherever they are started
    path = os.environ.get('PYTHONPATH', '')
    return {**os.environ, 'PYTHONPATH': str(ROOT) + (os.pathsep + path if path else '')}


def _kill(proc: subprocess.Popen) -> None:
    # each process leads its own group: a worker's nanny and its worker process go together
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=DEADLINE)


@contextlib.contextmanager
def loopback_cluster(tmp_path: Path, workers: int = 2, cwd: Path = ROOT):
    """
    Start a scheduler and single-threaded workers as processes on loopback; kill them after.

    :yields: (scheduler address, the worker processes)
    """
    port = _free_port()
    address = f'tcp://127.0.0.1:{port}'
    procs = []
    logs = []

    def start(args, name):
        log = (tmp_path / f'{name}.log').open('w')
        logs.append(log)
        proc = subprocess.Popen([sys.executable, '-m', *args], cwd=cwd, env=_env(),
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(proc)
        return proc

    try:
        start(['distributed.cli.dask_scheduler', '--host', '127.0.0.1', '--port', str(port),
               '--no-dashboard'], 'scheduler')
        deadline = time.monotonic() + DEADLINE
        while True:
            with socket.socket() as s:
                if s.connect_ex(('127.0.0.1', port)) == 0:
                    break
            assert time.monotonic() < deadline, 'the scheduler did not start'
            assert procs[0].poll() is None, (tmp_path / 'scheduler.log').read_text()
            time.sleep(0.1)
        worker_procs = [start(['distributed.cli.dask_worker', address, '--nthreads', '1',
                               '--nworkers', '1', '--no-dashboard', '--host', '127.0.0.1',
                               '--death-timeout', str(int(DEADLINE))], f'worker{k}')
                        for k in range(workers)]
        with distributed.Client(address, timeout=f'{DEADLINE}s') as client:
            client.wait_for_workers(workers, timeout=DEADLINE)
        yield address, worker_procs
    finally:
        for proc in reversed(procs):
            _kill(proc)
        for log in logs:
            log.close()


@pytest.fixture(scope='module')
def apart(tmp_path_factory):
    """Yield the address of a scheduler and two workers started as processes, elsewhere."""
    logs = tmp_path_factory.mktemp('apart')
    elsewhere = tmp_path_factory.mktemp('elsewhere')   # the workers' own folder
    with loopback_cluster(logs, cwd=elsewhere) as (address, _):
        yield address


def test_a_local_cluster_of_two_workers_gives_the_metrics_of_jobs_1(tmp_path, reference):
    out = tmp_path / 'local'
    assert run_cli(['--out', out, *SWEEP, '--cluster', 'local', '--jobs', 2]) == 0
    assert metrics(out) == reference['sweep']
    assert metrics(out)['estimators']['kalman']['points'][0]['ran']    # something was run


def test_a_scheduler_and_two_workers_started_apart_give_the_metrics_of_jobs_1(
        tmp_path, apart, reference):
    out = tmp_path / 'apart'
    assert run_cli(['--out', out, *SWEEP, '--cluster', apart]) == 0
    assert metrics(out) == reference['sweep']


def _store_lines(folder: Path) -> int:
    path = folder / STORE_NAME
    return path.read_text().count('\n') if path.exists() else 0


def test_a_worker_killed_mid_study_loses_nothing(tmp_path, reference):
    out = tmp_path / 'killed'
    tasks = sum(len(p['per_seed']) for d in reference['longer']['estimators'].values()
                for p in d['points'] if p['ran'])
    log = tmp_path / 'study.log'
    with loopback_cluster(tmp_path) as (address, workers), log.open('w') as err:
        study = subprocess.Popen(
            [sys.executable, '-m', 'manip_observer.cli.run_experiment', '--out', str(out),
             *LONGER, '--cluster', address], cwd=ROOT, env=_env(),
            stdout=err, stderr=subprocess.STDOUT, start_new_session=True)
        try:
            deadline = time.monotonic() + DEADLINE
            while _store_lines(out) < 1:   # the first results are in
                assert study.poll() is None and time.monotonic() < deadline, log.read_text()
                time.sleep(0.02)
            os.killpg(workers[0].pid, signal.SIGKILL)
            done_at_kill = _store_lines(out)
            study.wait(timeout=DEADLINE)
        finally:
            _kill(study)
        assert workers[0].poll() is not None          # that worker is gone
    assert study.returncode == 0, log.read_text()[-2000:]
    assert done_at_kill < tasks                       # killed in the middle of the study
    assert _store_lines(out) == tasks                 # every task once
    assert metrics(out) == reference['longer']


def test_resume_continues_a_killed_study_with_the_same_metrics(tmp_path, reference):
    out = tmp_path / 'resumed'
    study = subprocess.Popen(
        [sys.executable, '-m', 'manip_observer.cli.run_experiment', '--out', str(out),
         *LONGER, '--jobs', '1'], cwd=ROOT, env=_env(), stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + DEADLINE
        while _store_lines(out) < 3:
            assert study.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        os.killpg(study.pid, signal.SIGKILL)
    finally:
        _kill(study)
    assert not (out / 'metrics.json').exists()       # killed before the end
    before = [json.loads(line) for line in (out / STORE_NAME).read_text().splitlines()]
    with (out / STORE_NAME).open('a') as f:
        f.write('{"stage": "closed_loop", "id": "cut sh')   # a line a kill cut short
    assert run_cli(['--out', out, *LONGER, '--jobs', 1, '--resume']) == 0
    assert metrics(out) == reference['longer']
    # the finished runs were taken, not run again: their own run times are in the metrics
    times = {m['run_seconds'] for d in json.loads((out / 'metrics.json').read_text())[
        'estimators'].values() for p in d['points'] if p['ran'] for m in p['per_seed']}
    assert {e['result']['run_seconds'] for e in before} <= times


def test_jobs_runs_without_importing_dask(tmp_path):
    code = ('import sys\n'
            'from manip_observer.cli.run_experiment import main\n'
            f'code = main({["--out", str(tmp_path / "x"), *SWEEP, "--jobs", "2"]!r})\n'
            "assert not {'dask', 'distributed'} & set(sys.modules), 'dask imported'\n"
            'sys.exit(code)\n')
    res = subprocess.run([sys.executable, '-c', code], cwd=ROOT, env=_env(),
                         capture_output=True, text=True, timeout=DEADLINE)
    assert res.returncode == 0, res.stderr[-2000:]


def test_cluster_without_dask_installed_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, 'distributed', None)   # its import fails
    assert run_cli(['--out', tmp_path / 'x', *SWEEP, '--cluster', 'local']) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and "pip install 'dask[distributed]'" in err


def test_no_scheduler_at_the_address_is_one_clear_error():
    with pytest.raises(Exception, match='cannot reach a scheduler there') as info:
        Cluster(f'tcp://127.0.0.1:{_free_port()}', timeout=2.0)
    assert type(info.value).__name__ == 'BadInput'


def test_task_identity_covers_every_setting_and_a_cut_line_is_ignored(tmp_path):
    setup = Setup.from_params()
    task = (('observer', 3.0), setup, 'observer', 0)
    other = Setup.from_params()
    other.duration = setup.duration + 1e-9
    same = (('observer', 3.0), Setup.from_params(), 'observer', 0)
    assert task_id('closed_loop', task) == task_id('closed_loop', same)
    assert task_id('closed_loop', task) != task_id('closed_loop', task[:3] + (1,))
    assert task_id('closed_loop', task) != task_id('closed_loop', (task[0], other) + task[2:])
    with TaskStore(tmp_path) as store:
        store.put('closed_loop', task, {'x': [0.1, float('inf')], 'n': 3})
    with (tmp_path / STORE_NAME).open('a') as f:
        f.write('{"stage": "closed_lo')
    with TaskStore(tmp_path, resume=True) as store:
        assert store.get('closed_loop', task) == {'x': [0.1, float('inf')], 'n': 3}
        store.put('closed_loop', task[:3] + (1,), {'n': 4})
    with TaskStore(tmp_path, resume=True) as store:   # the cut line did not swallow the next
        assert store.get('closed_loop', task[:3] + (1,)) == {'n': 4}
    with TaskStore(tmp_path) as store:                # without resume: a fresh study
        assert store.get('closed_loop', task) is None


def test_map_tasks_gives_the_items_order_and_hears_of_every_task():
    seen = []
    items = [3, 1, 2, 5, 4]
    for jobs in (1, 2):
        seen.clear()
        assert map_tasks(abs, [-x for x in items], jobs,
                         on_result=lambda i, r: seen.append((i, r))) == items
        assert sorted(seen) == list(enumerate(items))


def _fleet(argv, capsys) -> tuple:
    code = replay_bag.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_fleet_compare_gives_a_table_per_bag_and_one_over_all(tmp_path, capsys):
    fleet = tmp_path / 'fleet'
    fleet.mkdir()
    for name in ('puma_paper_sqlite3', 'puma_paper_mcap'):
        (fleet / name).symlink_to(BAGS / name)
    names = ['observer', 'filtered_diff']
    one = tmp_path / 'one.json'
    code, _, err = _fleet([BAGS / 'puma_paper_sqlite3', '--compare', *names, '--report', one],
                          capsys)
    assert code == 0, err
    single = json.loads(one.read_text())['compare']
    reports = {}
    for jobs in ('1', '2'):
        reports[jobs] = tmp_path / f'fleet{jobs}.json'
        code, out, err = _fleet([fleet, '--compare', *names, '--jobs', jobs, '--report',
                                 reports[jobs]], capsys)
        assert code == 0, err
        assert out.count('estimators ranked by decimation cross-validation') == 2
        assert '2 bags: estimators ranked by the mean of their per-bag scores' in out
    fleet1 = json.loads(reports['1'].read_text())
    assert fleet1 == json.loads(reports['2'].read_text())
    # in the folder's order (names sorted); each bag's table is the one of that bag alone
    assert [Path(r['input']).name for r in fleet1['bags']] == ['puma_paper_mcap',
                                                               'puma_paper_sqlite3']
    mine = fleet1['bags'][1]
    assert {k: v for k, v in mine.items() if k != 'input'} == \
        {k: v for k, v in single.items() if k != 'input'}
    overall = fleet1['overall']
    assert overall['ranking'] == single['ranking']   # the two bags hold the same run
    for name in names:
        assert overall['estimators'][name]['score'] == pytest.approx(
            single['estimators'][name]['score'], rel=1e-12)


def test_overall_ranking_takes_the_mean_score_and_counts_only_scored_wins():
    def ranking(bag, scores):
        order = sorted(scores, key=lambda n: (scores[n] is None, scores[n] or 0.0))
        return {'input': bag, 'joints': ['a'], 'ranking': order,
                'estimators': {n: {'score': s, 'cv_err_rms': [s], 'rank': order.index(n) + 1}
                               for n, s in scores.items()}}
    res = overall_ranking([ranking('b1', {'x': 1.0, 'y': 2.0}),
                           ranking('b2', {'x': 5.0, 'y': 3.0}),
                           ranking('b3', {'x': None, 'y': None})])
    assert res['ranking'] == ['y', 'x']              # mean 2.5 against 3.0
    assert res['estimators']['y']['score'] == 2.5 and res['estimators']['x']['score'] == 3.0
    assert res['estimators']['x']['first'] == 1 and res['estimators']['y']['first'] == 1
    assert res['estimators']['x']['bags'] == 2 and res['estimators']['x']['mean_rank'] == 1.5


def test_fleet_on_workers_that_cannot_see_a_bag_is_refused_in_one_line(
        tmp_path, capsys, monkeypatch, apart):
    monkeypatch.chdir(ROOT)
    names = ['observer', 'filtered_diff']
    # a relative path: here the checkout's bag, on the workers (started in a folder of their
    # own) nothing
    code, _, err = _fleet(['bags/puma_paper_sqlite3', 'bags/puma_paper_mcap', '--compare',
                           *names, '--cluster', apart], capsys)
    assert code == 2 and err.count('\n') == 1
    assert 'cannot read bags/puma_paper_sqlite3' in err and 'no such file' in err
    reports = {}
    for how in (['--cluster', apart], ['--jobs', '1']):
        reports[how[0]] = tmp_path / f'{how[0][2:]}.json'
        code, _, err = _fleet([BAGS / 'puma_paper_sqlite3', BAGS / 'puma_paper_mcap',
                               '--compare', *names, *how, '--report', reports[how[0]]], capsys)
        assert code == 0, err
    assert json.loads(reports['--cluster'].read_text()) == \
        json.loads(reports['--jobs'].read_text())
