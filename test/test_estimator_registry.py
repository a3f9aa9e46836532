"""The estimators own their parameters: the registry gives them to the tables and the readers."""

from pathlib import Path
import re

from manip_observer.config import tables
from manip_observer.config.params import (ConfigError, estimator_options, gains_key,
                                          pipeline_settings)
from manip_observer.core.model import ArmModel, ModelError
from manip_observer.core.safety import check_rate
from manip_observer.estimators import estimator_settings, ESTIMATORS
from manip_observer.estimators.base import gains_setting, Setting, VelocityEstimator
from manip_observer.offline.closed_loop import Setup
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


class LowPassDifference(VelocityEstimator):
    """v(i) = v(i-1) + a Delta [(q(i) - q(i-1)) / Delta - v(i-1)]."""

    name = 'lowpass_diff'
    gain_doc = '1/s, a'
    GAINS = gains_setting('lowpass_diff_gains', '1/s per joint (or one for all): '
                          'lowpass_diff, corner a of the low-pass', '[20.0]')
    OPTIONS = (Setting('lowpass_diff_deadband', 'double', 'rad/s: lowpass_diff, a '
                       'difference below this reads as zero', 0.0, keyword='deadband',
                       low=0.0, high=100.0),)

    def _configure(self):
        self.deadband = float(self.settings['deadband'])

    def _check_stability(self, k, period):
        check_rate('lowpass_diff gains (a)', self.model, k, period)

    def _step(self, delta, q, tau):
        diff = (q - self.q_prev) / delta
        diff[np.abs(diff) < self.deadband] = 0.0
        self.estimate += self.gains * delta * (diff - self.estimate)


def _doc_example():
    """Return the class of docs/estimators.md's example, run as a module of the package."""
    text = (ROOT / 'docs' / 'estimators.md').read_text()
    section = text[text.index('## Adding an estimator'):]
    code = re.search(r'```python\n(.*?)```', section, re.S).group(1)
    scope = {'__name__': 'manip_observer.estimators.lowpass_diff',
             '__package__': 'manip_observer.estimators'}
    exec(compile(code, 'docs/estimators.md', 'exec'), scope)
    return scope['LowPassDifference']


@pytest.fixture(params=['test', 'doc'])
def registered(request, monkeypatch):
    """Register the example estimator (the one registry line) for one test."""
    cls = LowPassDifference if request.param == 'test' else _doc_example()
    monkeypatch.setitem(ESTIMATORS, cls.name, cls)
    return cls


@pytest.fixture(scope='module')
def arm():
    return ArmModel.from_urdf(ROOT / 'config' / 'puma560_links23.urdf')


def test_a_registered_estimator_is_in_the_observers_parameter_table(registered):
    table = {p.name: p for p in tables.observer_table()}
    assert 'lowpass_diff' in table['estimator'].choices
    assert 'lowpass_diff' in table['estimator'].description
    gains = table['lowpass_diff_gains']
    assert (gains.kind, gains.read_only, gains.default_doc) == ('double[]', False, '[20.0]')
    deadband = table['lowpass_diff_deadband']
    assert (deadband.kind, deadband.default, deadband.low, deadband.high) == \
        ('double', 0.0, 0.0, 100.0)
    node = tables.SHARED + tables.GUARDS + tables.observer_table()
    values = {'estimator': 'lowpass_diff', 'lowpass_diff_gains': [15.0],
              'lowpass_diff_deadband': 0.01}
    assert tables.check_section(node, values) == values
    with pytest.raises(tables.ParamError, match='lowpass_diff_deadband: -1.0 is outside'):
        tables.check_section(node, {**values, 'lowpass_diff_deadband': -1.0})


def test_a_registered_estimator_reads_its_own_options_and_gains(registered):
    assert gains_key('lowpass_diff') == 'lowpass_diff_gains'
    section = {'lowpass_diff_deadband': 0.01, 'kalman_steady_state': True,
               'friction_step': 'implicit', 'position_noise_stddev_deg': 0.5}
    assert estimator_options('lowpass_diff', section) == {'deadband': 0.01}
    assert estimator_options('lowpass_diff', {}) == {}
    with pytest.raises(ConfigError, match=r"^lowpass_diff_deadband: not a number \('x'\)$"):
        estimator_options('lowpass_diff', {'lowpass_diff_deadband': 'x'})


def test_a_registered_estimator_runs_from_a_parameter_section(registered, arm):
    settings = pipeline_settings(arm, {'estimator': 'lowpass_diff',
                                       'lowpass_diff_gains': [15.0],
                                       'lowpass_diff_deadband': 0.01})
    assert (settings.estimator, settings.gains, settings.options) == \
        ('lowpass_diff', [15.0], {'deadband': 0.01})
    est = settings.build(arm).estimator
    assert type(est) is registered
    assert est.gains.tolist() == [15.0, 15.0] and est.deadband == 0.01
    # a ramp of 0.3 rad/s: the low-pass of its exact difference converges to the slope
    period = 1.0 / 150.0
    for i in range(600):
        v = est.update(i * period, np.array([0.3, -0.3]) * i * period)
    assert np.allclose(v, [0.3, -0.3], atol=1e-6)
    with pytest.raises(ModelError, match='lowpass_diff gains'):
        pipeline_settings(arm, {'estimator': 'lowpass_diff',
                                'lowpass_diff_gains': [1e6]}).build(arm)


def test_a_registered_estimator_takes_its_parameters_from_the_experiments_file(
        registered, arm, tmp_path):
    path = tmp_path / 'params.yaml'
    path.write_text('observer:\n  ros__parameters:\n    lowpass_diff_gains: [15.0]\n'
                    '    lowpass_diff_deadband: 0.01\n')
    setup = Setup.from_params(str(path))
    assert setup.estimator_params == {'lowpass_diff_gains': [15.0],
                                      'lowpass_diff_deadband': 0.01}
    assert setup.gains_for('lowpass_diff') == [15.0]
    assert setup.options_for('lowpass_diff') == {'deadband': 0.01}
    settings = pipeline_settings(arm, setup.observer_section(), estimator='lowpass_diff')
    assert (settings.gains, settings.options) == ([15.0], {'deadband': 0.01})
    # the estimators with a field of their own keep it
    assert Setup.from_params().estimator_params == {}


def test_two_estimators_declaring_different_parameters_of_one_name_are_refused(monkeypatch):
    class Clash(LowPassDifference):
        name = 'clash'
        GAINS = gains_setting('kalman_gains', 'another meaning', '[1.0]')

    monkeypatch.setitem(ESTIMATORS, 'clash', Clash)
    with pytest.raises(ModelError, match='clash: parameter kalman_gains differs'):
        estimator_settings()


def test_the_shared_parameters_the_estimators_read_are_the_shared_tables():
    shared = {p.name: p for p in tables.SHARED}
    for setting in estimator_settings():
        if setting.shared:
            assert setting.name in shared, setting.name
            assert (setting.kind, setting.default) == \
                (shared[setting.name].kind, shared[setting.name].default), setting.name


def test_the_experiments_setup_fields_default_to_the_estimators_own():
    fields = Setup.__dataclass_fields__
    for setting in estimator_settings():
        if setting.name in fields:
            assert fields[setting.name].default == setting.default, setting.name
    setup = Setup()
    for name, cls in ESTIMATORS.items():
        assert {**cls.options, **setup.options_for(name)} == cls.options, name
        assert setup.gains_for(name) is None or cls.gain_key == 'gains'


def _names(text: str) -> set:
    return {w for w in re.split(r'[\s|]+', text) if w}


def test_launch_help_and_the_parameter_file_name_every_registered_estimator():
    usage = (ROOT / 'scripts' / 'launch.sh').read_text()
    listed = re.search(r"--estimator E +the observer's estimator: (.*?) \(default", usage, re.S)
    assert _names(listed.group(1)) == set(ESTIMATORS)
    yaml_text = (ROOT / 'config' / 'manip_observer.yaml').read_text()
    comment = re.search(r'^ +estimator: \w+ +# (.*)$', yaml_text, re.M)
    assert _names(comment.group(1)) == set(ESTIMATORS)
